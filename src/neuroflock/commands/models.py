"""``neuroflock models``: the trained models that ship with neuroflock.

Registered through ``neuroflock.commands.cli.COMMAND_MODULES``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

from neuroflock.core.errors import ConfigError
from neuroflock.learning import catalogue
from neuroflock.learning.modelio import read_meta, shipped_models


def register(sub: Any, add_run_flags: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add the ``models`` subcommand to the subparsers ``sub``."""
    p = sub.add_parser(
        "models",
        help="list the trained models that ship with neuroflock",
        description="The shipped models, usable by name wherever a model folder is taken "
        "(--model basic-dnn, dnc:basic-dnn; a folder of that name wins): scenario, "
        "architecture, parameters, training seeds, training wall time and the held-out "
        "figures recorded when they were shipped; * marks each scenario's recommended "
        "entry (what --controller dnc flies without --model), and an ensemble (dnc:NAME) "
        "lists its members. With a NAME: that model's provenance.",
    )
    p.add_argument("name", nargs="?", metavar="NAME", help="one shipped model: its details")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_models)


def model_summary(name: str, doc: dict[str, Any]) -> dict[str, Any]:
    """One shipped model's row of ``neuroflock models``: from its (checked) model.json."""
    arch = doc["architecture"]
    prov = doc.get("provenance") or {}
    held = doc.get("held_out") or {}
    shape = f"{arch['layers']} x {arch['hidden']} {arch['activation']}"
    if arch["arch"] == "set":  # phi is one layer; rho has `layers`
        shape = f"K {arch['tokens']}, rho {shape}"
    elif arch["arch"] == "message":  # M rounds of width-W messages, then rho
        carry = ", carry" if arch["carry"] else ""
        shape = f"K {arch['tokens']}, M {arch['rounds']} x W {arch['width']}{carry}, rho {shape}"
    if arch.get("phi_inputs", "pv") != "pv":  # set and message models only
        shape += f", phi {arch['phi_inputs']}"
    return {
        "name": name,
        "scenario": doc["scenario"]["name"],
        "arch": f"{arch['arch'].upper()} {shape}",
        "parameters": int(arch.get("parameters", 0)),
        "training_seeds": prov.get("training_seeds", [doc.get("training", {}).get("seed")]),
        "training_minutes": (
            round(prov["training_wall_seconds"] / 60, 1)
            if isinstance(prov.get("training_wall_seconds"), int | float)
            else None
        ),
        "held_out": held,
    }


def _held_out_text(held: dict[str, Any]) -> str:
    """``D 23.63 (+7.8% vs CMPC 21.92), IC 0.00%, 100 runs seed 0`` or ``-``."""
    if not held:
        return "-"
    parts = []
    if isinstance(held.get("diameter"), int | float):
        d = f"D {held['diameter']:.2f}"
        if isinstance(held.get("cmpc_diameter"), int | float) and held["cmpc_diameter"] > 0:
            gap = 100 * (held["diameter"] / held["cmpc_diameter"] - 1)
            d += f" ({gap:+.1f}% vs CMPC {held['cmpc_diameter']:.2f})"
        parts.append(d)
    for key, label in (("ic_rate", "IC"), ("oc_rate", "OC"), ("pc_rate", "PC")):
        if isinstance(held.get(key), int | float):
            parts.append(f"{label} {100 * held[key]:.2f}%")
    if held.get("runs") is not None:
        parts.append(f"{held['runs']} runs seed {held.get('seed')}")
    return ", ".join(parts)


def ensemble_summary(e: catalogue.Entry, rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """An ensemble's row: its members' architecture, summed parameters and seeds."""
    members = [rows[m] for m in e.members]
    return {
        "name": e.name,
        "scenario": e.scenario,
        "arch": f"ensemble of {len(members)}: {members[0]['arch']}",
        "parameters": sum(r["parameters"] for r in members),
        "training_seeds": [s for r in members for s in r["training_seeds"]],
        "training_minutes": None,
        "held_out": dict(e.held_out),
        "held_out_source": e.held_out_source,
        "members": list(e.members),
    }


def catalogue_rows(found: dict[str, Any]) -> list[dict[str, Any]]:
    """Every shipped model and ensemble in the catalogue's order (models it does not
    name last), each with ``role``, ``about`` and ``recommended``."""
    singles = {name: model_summary(name, read_meta(folder)) for name, folder in found.items()}
    rows = []
    for e in catalogue.ENTRIES:
        if e.is_ensemble:
            if not all(m in singles for m in e.members):
                continue
            row = ensemble_summary(e, singles)
        elif e.name in singles:
            row = singles.pop(e.name)
        else:
            continue
        row.update(
            role=e.role,
            about=e.about,
            recommended=catalogue.RECOMMENDED.get(e.scenario) == e.name,
        )
        rows.append(row)
    for row in singles.values():  # shipped but not catalogued: listed, never chosen
        row.update(role="", about="", recommended=False)
        rows.append(row)
    return rows


def cmd_models(args: argparse.Namespace) -> int:
    """``neuroflock models [NAME] [--json]``."""
    found = shipped_models()
    if args.name is not None:
        name = catalogue.canonical(args.name)
        if name not in found and not catalogue.ensemble_members(name):
            raise ConfigError(
                f"no shipped model {args.name!r} (shipped: {', '.join(found) or 'none'})"
            )
        ens = catalogue.entry(name)
        if ens is not None and ens.is_ensemble:
            row = next(r for r in catalogue_rows(found) if r["name"] == name)
            if args.json:
                print(json.dumps([row], indent=1))
                return 0
            for key in ("name", "scenario", "arch", "parameters", "about", "recommended"):
                print(f"{key}: {row[key]}")
            print(f"held out: {_held_out_text(row['held_out'])} ({row['held_out_source']})")
            print(f"members (dnc:{name} flies their mean): {', '.join(row['members'])}")
            return 0
        found = {name: found[name]}
    if args.name is not None:
        folder = found[name]
        doc = read_meta(folder)
        row = model_summary(name, doc)
        row["provenance"] = doc.get("provenance") or {}
        row["folder"] = str(folder)
        rows = [row]
    else:
        rows = catalogue_rows(found)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print("no shipped models")
        return 0
    if args.name is not None:
        row = rows[0]
        for key in ("name", "scenario", "arch", "parameters", "training_seeds", "folder"):
            print(f"{key}: {row[key]}")
        print(f"held out: {_held_out_text(row['held_out'])}")
        for key, value in row["provenance"].items():
            print(f"provenance.{key}: {value}")
        return 0
    head = ("name", "scenario", "architecture", "params", "seeds", "train min", "held out")
    table = [
        (
            ("* " if r["recommended"] else "  ")
            + ("  " if r["role"] == "member" else "")
            + r["name"],
            r["scenario"],
            r["arch"],
            f"{r['parameters']:,}",
            ",".join(str(s) for s in r["training_seeds"]),
            "-" if r["training_minutes"] is None else f"{r['training_minutes']:g}",
            _held_out_text(r["held_out"])
            + (f"; members: {', '.join(r['members'])}" if r.get("members") else ""),
        )
        for r in rows
    ]
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    print("  ".join(c.ljust(w) for c, w in zip(head, widths, strict=True)).rstrip())
    for line in table:
        print("  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip())
    print("(*: recommended for its scenario, what --controller dnc flies without --model)")
    return 0
