"""Closed-loop quality of every kept DAgger round of a model, on validation seeds.

``neuroflock train --dagger K`` keeps each round's model in ``MODEL/dagger/round-RRR/``.
This flies every ``--every``-th of them (and the last) on ``--runs`` flocks of
``--seed`` (default 2: neither the training seed 1 nor the evaluation seed 0, so a
round picked from this table was not picked on the evaluation runs) from the paper's
evaluation config of the model's scenario, and prints per round the on-policy MSE the
round started from, the final diameter (mean, SD), VC and IC states.

Usage::

    python benchmarks/dagger_rounds.py runs/models/collision-dnn-k --runs 20 [--every 2]
        [--agents 35] [--ref cmpc]

``--ref cmpc`` also flies CMPC on the same flocks for the ratio column.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path, help="model folder written by train --dagger")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--agents", type=int, default=0, help="flock size (0: the config's)")
    ap.add_argument("--every", type=int, default=1, help="every k-th round (and the last)")
    ap.add_argument("--ref", default="", help="a reference controller, e.g. cmpc")
    args = ap.parse_args()

    from neuroflock.api import simulate
    from neuroflock.evaluation.reproduce import EVALUATIONS, paper_config
    from neuroflock.learning.modelio import load_model

    rounds = sorted((args.model / "dagger").glob("round-*/round.json"))
    if not rounds:
        raise SystemExit(f"{args.model}: no kept DAgger rounds (train --dagger K)")
    picked = [p for i, p in enumerate(rounds, 1) if i % args.every == 0 or p == rounds[-1]]
    scenario = load_model(rounds[0].parent / "model").scenario
    cfg = paper_config(EVALUATIONS[scenario][0])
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
    print("| round | on-policy MSE | D | SD | D / ref | VC | IC states | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    for path in picked:
        rec = json.loads(path.read_text())
        t0 = time.perf_counter()
        run = dataclasses.replace(cfg, controller="dnc", model=str(path.parent / "model"))
        m = simulate(run).metrics
        ratio = f"{m.final_diameter_mean / ref_d:.3f}" if ref_d else "-"
        print(
            f"| {rec['round']} | {rec['on_policy_mse']:.4f} | {m.final_diameter_mean:.2f} | "
            f"{m.final_diameter_sd:.2f} | {ratio} | {m.final_vc_mean:.4f} | {m.ic_count} | "
            f"{time.perf_counter() - t0:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
