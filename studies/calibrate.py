"""Closed-loop calibration of CMPC / DMPC: one table row per setting.

Every setting is judged by what the closed loop does (final diameter, velocity
convergence, collisions, minimum distance), never by the cost of one solve. The
default seed is 1000: calibration seeds (1000 and up) are disjoint from the
evaluation seeds (seed 0, runs 0..99; the slow test uses seed 0, runs 0..19). Pass
``--evaluate`` to run on the evaluation seed 0 instead (for the final table only,
never to choose a value).

Usage::

    python studies/calibrate.py basic --controller cmpc --runs 20 \\
        --grid cmpc.r=3.5,3.75,4 --grid cmpc.rule=adam,fixed --set cmpc.iterations=30

``--grid KEY=V1,V2`` sweeps (the product of all grids); ``--set KEY=V`` fixes a field.
``--json FILE`` appends one JSON line per row; ``--table FILE`` prints such a file as a
Markdown table (no simulation). Thread settings: one XLA thread and no
YNNPACK fusions (set below, before JAX starts: small batched work is fastest and most
stable that way on this 2-core machine).
"""

from __future__ import annotations

import os

os.environ.setdefault(
    "XLA_FLAGS",
    "--xla_cpu_multi_thread_eigen=false --xla_cpu_experimental_ynn_fusion_type=",
)

import argparse
import itertools
import json
import time
from typing import Any

import numpy as np

from neuroflock.api import simulate
from neuroflock.core.config import RunConfig, override

CALIBRATION_SEED = 1000
EVALUATION_SEED = 0

# The paper's numbers (SPEC section 6) for the table's last columns.
PAPER = {
    ("basic", "cmpc"): "D 22.01 +- 2.65, VC 0.0303",
    ("basic", "dmpc"): "D 21.12 +- 2.54, VC 0.0376",
    ("collision", "cmpc"): "D 21.44 +- 1.88, VC 0.1449, IC 0",
    ("collision", "dmpc"): "D 61.74 +- 34.88, VC 0.2499, IC 17 (0.05%)",
    ("obstacles", "dmpc"): "OC 569 (1.70%); DNC 311 (0.93%)",
    ("predator", "dmpc"): "PC 2130 (6.38%); DNC 1621 (4.85%)",
    ("obstacles", "cmpc"): "no CMPC row; DNC OC 311 (0.93%)",
    ("predator", "cmpc"): "no CMPC row; DNC PC 1621 (4.85%)",
}


def run(cfg: RunConfig) -> dict[str, Any]:
    """Simulate ``cfg`` and return its table row (metrics plus wall time)."""
    t0 = time.perf_counter()
    res = simulate(cfg)
    wall = time.perf_counter() - t0
    m = res.metrics
    return {
        "diameter": m.final_diameter_mean,
        "diameter_sd": m.final_diameter_sd,
        "vc": m.final_vc_mean,
        "vc_sd": m.final_vc_sd,
        "ic": m.ic_count,
        "ic_rate": m.ic_rate,
        "oc": m.oc_count,
        "oc_rate": m.oc_rate,
        "pc": m.pc_count,
        "pc_rate": m.pc_rate,
        "min_dist": m.min_distance,
        "min_obs": m.min_obstacle_distance,
        "min_pred": m.min_predator_distance,
        "components": m.components_final_mean,
        "arrived": m.target_arrived_fraction,
        "wall_s": wall,
    }


def fmt(row: dict[str, Any]) -> str:
    """One line of the table."""

    def f(x: Any, spec: str) -> str:
        return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else spec % x

    return (
        f"D {row['diameter']:7.2f} +- {row['diameter_sd']:5.2f}  VC {row['vc']:.4f} +- "
        f"{row['vc_sd']:.4f}  IC {row['ic']:5d} ({100 * row['ic_rate']:.2f}%)  "
        f"OC {row['oc']:5d} ({100 * row['oc_rate']:.2f}%)  "
        f"PC {row['pc']:5d} ({100 * row['pc_rate']:.2f}%)  "
        f"dmin {f(row['min_dist'], '%.2f')}  obs {f(row['min_obs'], '%.2f')}  "
        f"pred {f(row['min_pred'], '%.2f')}  comp {row['components']:.2f}  "
        f"{row['wall_s']:6.1f}s"
    )


def markdown(path: str) -> str:
    """The JSON lines of ``path`` as a Markdown table (rates in percent)."""
    head = (
        "| scenario | ctrl | setting | runs | seed | D | VC | IC | OC | PC | min d | "
        "min obs | min pred | comp | at g |\n|" + "---|" * 15
    )
    lines = [head]
    with open(path) as fh:
        for line in fh:
            r = json.loads(line)
            label = " ".join(f"{k.split('.', 1)[-1]}={v}" for k, v in r["setting"].items())

            def opt(x: Any) -> str:
                return "-" if x is None else f"{x:.2f}"

            lines.append(
                f"| {r['scenario']} | {r['controller']} | {label or 'defaults'} | {r['runs']} | "
                f"{r['seed']} | {r['diameter']:.2f} +- {r['diameter_sd']:.2f} | "
                f"{r['vc']:.4f} +- {r['vc_sd']:.4f} | {r['ic']} ({100 * r['ic_rate']:.2f}%) | "
                f"{r['oc']} ({100 * r['oc_rate']:.2f}%) | {r['pc']} ({100 * r['pc_rate']:.2f}%) | "
                f"{opt(r['min_dist'])} | {opt(r['min_obs'])} | {opt(r['min_pred'])} | "
                f"{r['components']:.2f} | {opt(r['arrived'])} |"
            )
    return "\n".join(lines)


def _parse(items: list[str]) -> list[tuple[str, list[str]]]:
    out = []
    for item in items:
        key, _, values = item.partition("=")
        out.append((key.strip(), [v.strip() for v in values.split(",")]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?")
    ap.add_argument("--controller", default="cmpc")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--time", type=float, default=100.0)
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--seed", type=int, default=CALIBRATION_SEED)
    ap.add_argument("--evaluate", action="store_true", help="use the evaluation seed 0")
    ap.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", help="append one JSON line per row to this file")
    ap.add_argument("--table", help="print this JSON-lines file as a Markdown table and exit")
    args = ap.parse_args()
    if args.table:
        print(markdown(args.table))
        return
    if args.scenario is None:
        ap.error("a scenario is required (or --table FILE)")
    seed = EVALUATION_SEED if args.evaluate else args.seed
    if not args.evaluate and seed < CALIBRATION_SEED:
        ap.error(f"calibration seeds start at {CALIBRATION_SEED} (seed 0 is for evaluation)")
    base = override(
        RunConfig(),
        {
            "scenario.name": args.scenario,
            "scenario.agents": args.agents,
            "controller": args.controller,
            "runs": args.runs,
            "time": args.time,
            "seed": seed,
            **dict(kv.split("=", 1) for kv in args.set),
        },
    )
    grid = _parse(args.grid)
    keys = [k for k, _ in grid]
    print(
        f"{args.scenario} / {args.controller}: {args.runs} runs of seed {seed}, "
        f"{args.time:g} time units, n = {args.agents}; fixed: {args.set or 'defaults'}"
    )
    print(f"paper: {PAPER.get((args.scenario, args.controller), '-')}")
    for values in itertools.product(*[v for _, v in grid]) if grid else [()]:
        setting = dict(zip(keys, values, strict=True))
        cfg = override(base, setting)
        row = run(cfg)
        label = " ".join(f"{k}={v}" for k, v in setting.items()) or "defaults"
        print(f"{label:40s} {fmt(row)}", flush=True)
        if args.json:
            with open(args.json, "a") as fh:
                rec = {
                    "scenario": args.scenario,
                    "controller": args.controller,
                    "runs": args.runs,
                    "seed": seed,
                    "time": args.time,
                    "agents": args.agents,
                    "fixed": args.set,
                    "setting": setting,
                    **row,
                }
                fh.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
