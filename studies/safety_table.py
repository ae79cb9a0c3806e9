"""The safety filter's must-show table (docs/safety.md): every shipped DNC, Reynolds
and DMPC with and without the filter, on the same initial states of seed 0.

Usage:
  python studies/safety_table.py run OUT.jsonl --runs 10 --agents 30 [--only dnc,reynolds]
  python studies/safety_table.py table OUT.jsonl [MORE.jsonl ...]

``run`` appends one JSON line per (scenario, controller, filter) to OUT.jsonl (each
row is what ``neuroflock simulate SCEN --controller C [--model M] --agents N --runs R
--seed 0 --time 100 [--obstacles K] --safety cbf|none`` writes to metrics.json, cut to
the table's columns); ``--only`` keeps the jobs whose tag ``scenario:obstacles:
controller:model`` contains one of the words; rerun after a kill, it skips the rows
OUT already holds; it writes ``stamp.json`` (version, commit, machine) beside OUT for
the results pages. ``table`` prints the markdown table.
Run it with one XLA thread on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from neuroflock import RunConfig, ScenarioConfig, simulate
from neuroflock.core.config import SafetyConfig
from neuroflock.core.version import run_stamp

JOBS = [
    ("basic", 5, "dnc", "basic-dnn"),
    ("collision", 5, "dnc", "collision-dnn"),
    ("obstacles", 5, "dnc", "obstacles-dnn"),
    ("obstacles", 10, "dnc", "obstacles-dnn"),
    ("predator", 5, "dnc", "predator-dnn"),
    ("basic3d", 5, "dnc", "basic3d-dnn"),
    ("basic", 5, "dnc", "basic-lstm"),
    ("collision", 5, "dnc", "collision-lstm"),
    ("basic", 5, "dnc", "basic-set"),
    ("collision", 5, "dnc", "collision-set"),
    ("predator", 5, "dnc", "predator-set-seed0"),
    ("basic3d", 5, "dnc", "basic3d-set"),
    ("obstacles", 5, "dnc", "obstacles-set-seed2"),
    ("obstacles", 10, "dnc", "obstacles-set-seed2"),
    # The three-seed ensembles of the obstacle and predator set models (#27).
    ("obstacles", 5, "dnc", "obstacles-set"),
    ("obstacles", 10, "dnc", "obstacles-set"),
    ("predator", 5, "dnc", "predator-set"),
    # No longer shipped: neuroflock train --recipe studies/recipes/basic-set-pv.toml
    # --out runs/models/basic-set-pv first.
    ("basic", 5, "dnc", "runs/models/basic-set-pv"),
    ("basic", 5, "dnc", "basic-dnn-robust"),
    ("basic", 5, "reynolds", ""),
    ("collision", 5, "reynolds", ""),
    ("obstacles", 5, "reynolds", ""),
    ("obstacles", 10, "reynolds", ""),
    ("predator", 5, "reynolds", ""),
    ("basic3d", 5, "reynolds", ""),
    ("collision", 5, "dmpc", ""),
    ("obstacles", 10, "dmpc", ""),
    ("obstacles", 5, "dmpc", ""),
    ("predator", 5, "dmpc", ""),
    ("basic", 5, "dmpc", ""),
    ("basic3d", 5, "dmpc", ""),
]
KEYS = [
    "ic_count",
    "oc_count",
    "pc_count",
    "min_distance",
    "min_obstacle_distance",
    "min_predator_distance",
    "final_diameter_mean",
    "final_diameter_sd",
    "modified_steps",
    "modified_fraction",
    "mean_delta_acc",
    "braking_steps",
    "infeasible_steps",
    "uncertified_steps",
    "target_arrived_fraction",
]


def _done(out: Path) -> set[tuple]:
    """The (scenario, obstacles, controller, model, filter, agents, runs) rows in OUT."""
    if not out.exists():
        return set()
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    return {_key(r) for r in rows}


def _key(r: dict) -> tuple:
    names = ("scenario", "obstacles", "controller", "model", "filter", "agents", "runs")
    return tuple(r[k] for k in names)


def run(out: Path, runs: int, agents: int, only: list[str] | None) -> None:
    # Rerunning the same command after a kill skips the rows OUT already holds.
    done = {k[:5] for k in _done(out) if k[5:] == (agents, runs)}
    # The results pages (scripts/results_pages.py --safety) stamp the table with it.
    stamp = out.parent / "stamp.json"
    if not stamp.exists():
        stamp.write_text(json.dumps(run_stamp(), indent=1) + "\n")
    for scen, obstacles, ctrl, model in JOBS:
        tag = f"{scen}:{obstacles}:{ctrl}:{model}"
        if only and not any(w in tag for w in only):
            continue
        if model.startswith("runs/") and not Path(model).exists():
            print(f"skipped {tag}: {model} is not trained here (see the comment in JOBS)")
            continue
        for filt in ("none", "cbf"):
            if (scen, obstacles, ctrl, model, filt) in done:
                continue
            cfg = RunConfig(
                scenario=ScenarioConfig(name=scen, agents=agents, obstacles=obstacles),
                controller=ctrl,
                model=model,
                runs=runs,
                time=100.0,
                seed=0,
                safety=SafetyConfig(filter=filt),
            )
            t0 = time.time()
            s = simulate(cfg).summary()
            row = {
                "scenario": scen,
                "obstacles": obstacles,
                "controller": ctrl,
                "model": model,
                "filter": filt,
                "agents": agents,
                "runs": runs,
                "seconds": round(time.time() - t0, 1),
                **{k: s.get(k) for k in KEYS},
            }
            print(json.dumps(row), flush=True)
            with out.open("a") as fh:
                fh.write(json.dumps(row) + "\n")


def _num(x: object, digits: int = 2) -> str:
    if x is None:
        return "-"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def table(paths: list[Path]) -> None:
    rows = [json.loads(line) for p in paths for line in p.read_text().splitlines() if line]
    groups: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        key = (r["agents"], r["scenario"], r["obstacles"], r["controller"], r["model"])
        groups.setdefault(key, {})[r["filter"]] = r
    print(
        "| n | runs | scenario | controller | filter | IC | OC | PC | min dist | min obst | "
        "min pred | D | D change | modified | mean dA | braking | infeasible | uncert |"
    )
    print("|" + "---|" * 18)
    for (n, scen, obstacles, ctrl, model), by in groups.items():
        where = f"{scen} ({obstacles})" if scen == "obstacles" else scen
        for filt in ("none", "cbf"):
            r = by.get(filt)
            if r is None:
                continue
            base = by.get("none")
            change = (
                f"{100 * (r['final_diameter_mean'] / base['final_diameter_mean'] - 1):+.1f}%"
                if filt == "cbf" and base
                else ""
            )
            frac = r["modified_fraction"]
            print(
                f"| {n} | {r['runs']} | {where} | {model or ctrl} | {filt} | {r['ic_count']} | "
                f"{r['oc_count'] if scen == 'obstacles' else '-'} | "
                f"{r['pc_count'] if scen == 'predator' else '-'} | {_num(r['min_distance'])} | "
                f"{_num(r['min_obstacle_distance'])} | {_num(r['min_predator_distance'])} | "
                f"{_num(r['final_diameter_mean'])} | {change} | "
                f"{'-' if frac is None else f'{100 * frac:.2f}%'} | "
                f"{_num(r['mean_delta_acc'], 4)} | {_num(r['braking_steps'])} | "
                f"{_num(r['infeasible_steps'])} | {_num(r['uncertified_steps'])} |"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out", type=Path)
    r.add_argument("--runs", type=int, default=10)
    r.add_argument("--agents", type=int, default=30)
    r.add_argument("--only", default="")
    t = sub.add_parser("table")
    t.add_argument("paths", type=Path, nargs="+")
    args = ap.parse_args()
    if args.cmd == "run":
        run(args.out, args.runs, args.agents, args.only.split(",") if args.only else None)
    else:
        table(args.paths)


if __name__ == "__main__":
    main()
