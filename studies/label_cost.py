"""Wall time of one DAgger labelling pass (learner rollout + CMPC labels) per kept round.

Flies ``--runs`` flocks (seed 1, runs from 3000: no training run) of the model's
scenario with the learner of each named kept round of MODEL (``MODEL/dagger/round-RRR``)
and CMPC labelling every state, twice per round (the first call of the first round
compiles), and prints the seconds and the on-policy MSE. ``--set`` overrides the
evaluation config, e.g. the teacher's margin the model was trained with.

    python studies/label_cost.py runs/models/obstacles-dnn-d35 --set scenario.dmin=3.5 \\
        --rounds 1,36
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--rounds", default="1", help="comma list of kept rounds")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE config override")
    args = ap.parse_args()

    from neuroflock.core.config import override
    from neuroflock.learning.modelio import load_model
    from neuroflock.workflows.dagger import rollout_and_label
    from neuroflock.workflows.reproduce.profiles import PROFILES, paper_config

    scenario = load_model(args.model).scenario
    cfg = paper_config(PROFILES["paper"].evaluations[scenario][0])
    cfg = dataclasses.replace(cfg, runs=args.runs, seed=1, first_run=3000)
    cfg = override(cfg, dict(kv.split("=", 1) for kv in args.set))
    for r in (int(x) for x in args.rounds.split(",")):
        model = load_model(args.model / "dagger" / f"round-{r:03d}" / "model")
        for rep in range(2):
            t = time.perf_counter()
            _, _, mse = rollout_and_label(model, cfg)
            took = time.perf_counter() - t
            print(f"round {r}, call {rep + 1}: {took:.1f} s, on-policy MSE {mse:.3f}", flush=True)


if __name__ == "__main__":
    main()
