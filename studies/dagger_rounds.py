"""Closed-loop quality of every kept DAgger round of a model, on validation seeds.

``neuroflock train --dagger K`` keeps each round's model in ``MODEL/dagger/round-RRR/``.
This flies every ``--every``-th of them (and the last; a model folder without kept
rounds: the model itself) on ``--runs`` flocks of
``--seed`` (default 2: neither the training seed 1 nor the evaluation seed 0, so a
round picked from this table was not picked on the evaluation runs) from the paper's
evaluation config of the model's scenario, and prints per round the on-policy MSE the
round started from, the final diameter (mean, SD), VC and IC states.

Usage::

    python studies/dagger_rounds.py runs/models/collision-dnn-k --runs 20 [--every 2]
        [--agents 35] [--ref cmpc] [--first 31] [--last 40]

``--ref cmpc`` also flies CMPC on the same flocks for the ratio column; ``--curve``
adds a line per model with the mean diameter at t = 3, 10, 20, 40, 70, 100.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

CURVE_TIMES = (3.0, 10.0, 20.0, 40.0, 70.0, 100.0)


def curve_line(label: str, metrics) -> str:
    """The mean diameter of ``metrics`` at :data:`CURVE_TIMES` (nearest control step)."""
    import numpy as np

    t, d = metrics.curves["time"], metrics.curves["diameter_mean"]
    at = [int(np.argmin(np.abs(t - x))) for x in CURVE_TIMES if x <= t[-1]]
    return f"{label} D(t): " + ", ".join(f"t={t[i]:.0f} {d[i]:.2f}" for i in at)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path, help="model folder written by train --dagger")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--agents", type=int, default=0, help="flock size (0: the config's)")
    ap.add_argument("--every", type=int, default=1, help="every k-th round (and the last)")
    ap.add_argument("--first", type=int, default=1, help="skip the rounds before this one")
    ap.add_argument("--last", type=int, default=0, help="skip the rounds after this one")
    ap.add_argument("--ref", default="", help="a reference controller, e.g. cmpc")
    ap.add_argument("--curve", action="store_true", help="diameter over time per model")
    args = ap.parse_args()

    from neuroflock.api import simulate
    from neuroflock.learning.modelio import load_model
    from neuroflock.workflows.reproduce.profiles import PROFILES, paper_config

    kept = sorted((args.model / "dagger").glob("round-*/round.json"))
    # Rounds are numbered from 1 without gaps (train --dagger writes them in order).
    rounds = kept[args.first - 1 : args.last or None]
    if kept and not rounds:
        raise SystemExit(f"{args.model}: no kept round in {args.first}..{args.last or len(kept)}")
    if rounds:
        picked = [
            (json.loads(p.read_text()), p.parent / "model")
            for i, p in enumerate(rounds, args.first)
            if i % args.every == 0 or p == rounds[-1]
        ]
    else:  # a model without kept rounds: its own record of the last round, if any
        history = load_model(args.model).meta.get("dagger") or [
            {"round": 0, "on_policy_mse": float("nan")}
        ]
        picked = [(history[-1], args.model)]
    scenario = load_model(picked[0][1]).scenario
    cfg = paper_config(PROFILES["paper"].evaluations[scenario][0])
    scen = cfg.scenario
    if args.agents:
        scen = dataclasses.replace(scen, agents=args.agents)
    cfg = dataclasses.replace(cfg, scenario=scen, runs=args.runs, seed=args.seed)
    print(f"{args.model}: {scenario}, {scen.agents} agents, {args.runs} runs of seed {args.seed}")
    ref_d = None
    if args.ref:
        m = simulate(dataclasses.replace(cfg, controller=args.ref)).metrics
        ref_d = m.final_diameter_mean
        print(
            f"{args.ref}: D {m.final_diameter_mean:.2f} +- {m.final_diameter_sd:.2f}, "
            f"VC {m.final_vc_mean:.4f}, IC {m.ic_count}"
        )
        if args.curve:
            print(curve_line(args.ref, m))
    print("| round | on-policy MSE | D | SD | D / ref | VC | IC states | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    curves, scores = [], []
    for rec, folder in picked:
        t0 = time.perf_counter()
        run = dataclasses.replace(cfg, controller="dnc", model=str(folder))
        m = simulate(run).metrics
        ratio = f"{m.final_diameter_mean / ref_d:.3f}" if ref_d else "-"
        print(
            f"| {rec['round']} | {rec['on_policy_mse']:.4f} | {m.final_diameter_mean:.2f} | "
            f"{m.final_diameter_sd:.2f} | {ratio} | {m.final_vc_mean:.4f} | {m.ic_count} | "
            f"{time.perf_counter() - t0:.0f} |",
            flush=True,
        )
        curves.append(curve_line(f"round {rec['round']}", m))
        scores.append((m.final_diameter_mean, m.ic_count, rec["round"], folder))
    if args.curve:
        print("\n".join(curves))
    # Model selection on these validation flocks: the smallest diameter without collisions.
    ok = [x for x in scores if x[1] == 0] or scores
    d, _, r, folder = min(ok, key=lambda x: x[0])
    print(f"smallest D without IC on seed {args.seed}: round {r} ({folder}), D {d:.2f}")


if __name__ == "__main__":
    main()
