"""Copy a trained model into the package (src/neuroflock/learning/shipped/NAME) with its
provenance and held-out figures in model.json.

    python scripts/ship_model.py runs/report-paper/models/collision-dnn-s0/model \
        collision-dnn --eval runs/report-paper/eval/collision

Only model.json and weights.safetensors are shipped (no checkpoint, no DAgger rounds);
the per-epoch history is dropped (it stays in the source folder). ``--eval`` names an
evaluation folder (``neuroflock evaluate`` or a reproduce stage) holding the model's row
and CMPC's: their final diameter, VC, IC/OC/PC rates, components and runs become
``held_out`` (with ``one_piece``, the fraction of runs ending in one piece, where the
folder kept the trajectories).
Provenance the training did not record (models trained before it did, and message
models, whose trainer records neither) comes from the flags: ``--command``,
``--git-commit``. A message model has no dataset: its ``checkpoint_sha256`` names its
data.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.io import write_json
from neuroflock.learning.modelio import (
    META_FILE,
    WEIGHTS_FILE,
    load_model,
    read_meta,
    seed_blocks,
)
from neuroflock.spatial.pairs import components
from neuroflock.workflows.dataset.reader import open_dataset

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "neuroflock" / "learning" / "shipped"


def portable(path: Path | str) -> str:
    """``path`` as a shipped file may record it: never this machine's absolute prefix.

    A path under a ``runs`` folder is kept from ``runs/`` on (the convention of the
    other shipped models); another absolute path is made relative to the working
    directory when it lies below it, else reduced to its last two parts.
    """
    p = Path(path)
    if not p.is_absolute():
        return p.as_posix()
    parts = p.parts
    if "runs" in parts:
        return Path(*parts[len(parts) - parts[::-1].index("runs") - 1 :]).as_posix()
    try:
        return p.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return Path(*parts[-2:]).as_posix()


def _row(rows: dict[str, Any], label: str | None, model: Path) -> tuple[str, dict[str, Any]]:
    """The evaluation row of the model: ``label`` or the one dnc-* row naming it."""
    if label:
        return label, rows[label]
    names = {model.name, model.parent.name}
    hits = [k for k in rows if k.startswith("dnc-") and k[4:] in names]
    if len(hits) != 1:
        sys.exit(f"cannot tell the model's row among {sorted(rows)}: give --label")
    return hits[0], rows[hits[0]]


def one_piece(row: Path) -> float | None:
    """The fraction of the row's runs whose flock ends in one piece (one component of
    agents joined closer than the scenario's r, as ``components_final`` counts them),
    from its ``trajectories.npz``; None when the row kept no trajectories."""
    traj, config = row / "trajectories.npz", row / "config.toml"
    if not (traj.is_file() and config.is_file()):
        return None
    r = float(tomllib.loads(config.read_text())["scenario"]["r"])
    final = np.load(traj, allow_pickle=False)["pos"][:, -1]  # (runs, n, dim)
    return float(np.mean([components(p, r) == 1 for p in final]))


def held_out(folder: Path, label: str | None, model: Path, cmpc: Path | None) -> dict[str, Any]:
    """The ``held_out`` block of model.json from evaluation folder(s)."""
    doc = json.loads((folder / "evaluation.json").read_text())
    name, row = _row(doc["rows"], label, model)
    base = json.loads(((cmpc or folder) / "evaluation.json").read_text())["rows"].get("cmpc")
    out: dict[str, Any] = {
        "evaluation": portable(folder),
        "row": name,
        "scenario": row["scenario"],
        "agents": row["agents"],
        "runs": row["runs"],
        "seed": row["seed"],
        "time": row["time"],
        "diameter": row["final_diameter_mean"],
        "diameter_sd": row["final_diameter_sd"],
        "vc": row["final_vc_mean"],
        "ic_rate": row["ic_rate"],
        "components": row["components_final_mean"],
    }
    piece = one_piece(folder / name)
    if piece is not None:
        out["one_piece"] = piece
    # The scenario's own hazard: obstacles' OC rate, the predator's PC rate.
    key = {"obstacles": "oc_rate", "predator": "pc_rate"}.get(row["scenario"])
    if key is not None and row.get(key) is not None:
        out[key] = row[key]
    if base is not None:
        if (base["seed"], base["runs"], base["agents"]) != (
            row["seed"],
            row["runs"],
            row["agents"],
        ):
            sys.exit("the CMPC row was not evaluated on the same runs as the model")
        out["cmpc_diameter"] = base["final_diameter_mean"]
        out["cmpc_ic_rate"] = base["ic_rate"]
        base_piece = one_piece((cmpc or folder) / "cmpc")
        if "one_piece" in out and base_piece is not None:
            out["cmpc_one_piece"] = base_piece
        for key in ("oc_rate", "pc_rate"):
            if key in out:
                out[f"cmpc_{key}"] = base[key]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="trained model folder")
    ap.add_argument("name", help="shipped name, e.g. basic-dnn")
    ap.add_argument("--eval", type=Path, required=True, help="evaluation folder of the model")
    ap.add_argument("--label", help="the model's row in the evaluation (default: found)")
    ap.add_argument("--cmpc-eval", type=Path, help="evaluation folder of CMPC (default --eval)")
    ap.add_argument("--command", help="the training command, if model.json lacks it")
    ap.add_argument("--git-commit", help="the code's commit, if model.json lacks it")
    ap.add_argument(
        "--data", type=Path, help="the training dataset, if model.json does not name it"
    )
    ap.add_argument("--note", help="a remark kept in provenance.note (e.g. on its wall time)")
    ap.add_argument(
        "--member-of",
        help="the shipped ensemble this model is a member of (provenance.member_of, e.g. "
        "obstacles-set; name it ENSEMBLE-seedK): list it in learning/catalogue.py too, "
        "which is what neuroflock models and the quick profile read",
    )
    args = ap.parse_args()

    load_model(args.model)  # the whole check: schema, weights' checksum and shapes
    doc = read_meta(args.model)
    prov = dict(doc.get("provenance") or {})
    if args.command:
        prov["command"] = args.command
    if args.git_commit:
        prov["git_commit"] = args.git_commit
    if not prov.get("command"):
        sys.exit("model.json records no training command: give --command")
    data = args.data or (Path(doc["data"]["path"]) if doc["data"].get("path") else None)
    message = doc["architecture"]["arch"] == "message"
    if message and not prov.get("checkpoint_sha256"):
        sys.exit("model.json records no checkpoint_sha256 (a message model's data)")
    # A message model flies its own data (no dataset): the checkpoint that holds them
    # (its SHA-256, recorded by the trainer) identifies them instead.
    if not message and not prov.get("dataset_fingerprint"):
        if data is None or not data.exists():
            sys.exit("model.json names no dataset to fingerprint: give --data STORE")
        prov["dataset_fingerprint"] = open_dataset(data).fingerprint()
    seed = doc["training"].get("seed", doc["recipe"]["fit"]["seed"])  # message: recipe's
    prov.setdefault("training_seeds", [int(seed)])
    blocks = seed_blocks(doc["data"].get("seeds"))
    prov.setdefault("data_seed", sorted({int(b["seed"]) for b in blocks}))
    if "training_wall_seconds" not in prov:
        first = float(doc["metrics"]["wall_seconds"])
        rounds = sum(float(r.get("wall_seconds", 0.0)) for r in doc.get("dagger") or [])
        prov["training_wall_seconds"] = round(first + rounds, 2)
    if args.note:
        prov["note"] = args.note
    prov["shipped_as"] = args.name
    if args.member_of:
        prov["member_of"] = args.member_of
    prov["source_folder"] = portable(args.model)
    if doc["data"].get("path"):
        doc["data"]["path"] = portable(doc["data"]["path"])
    # The command is kept as it was typed, except its absolute paths (portable's rule).
    prov["command"] = " ".join(
        portable(w) if w.startswith("/") else w for w in prov["command"].split(" ")
    )
    doc["provenance"] = prov
    doc["held_out"] = held_out(args.eval, args.label, args.model, args.cmpc_eval)
    doc.pop("history", None)

    dest = SHIPPED / args.name
    tmp = SHIPPED / f".{args.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shutil.copyfile(args.model / WEIGHTS_FILE, tmp / WEIGHTS_FILE)
    write_json(tmp / META_FILE, doc)
    load_model(tmp)  # what ships must load
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)
    size = sum(p.stat().st_size for p in dest.iterdir())
    print(f"shipped {args.name}: {dest} ({size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
