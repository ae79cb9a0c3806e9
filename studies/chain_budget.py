"""What does the quick profile's chain check cost, and does its DNN flock? (#31)

Trains the chain check's basic DNN as ``neuroflock reproduce --profile quick`` does
(its data, first fit and DAgger rounds), with some budget fields of the profile
replaced, flies it on the chain check's evaluation runs of seed 0 and prints one line:
the fields, the seconds of each part, and the final diameter, colliding states and
connected components.

Usage::

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        python studies/chain_budget.py runs/chain-6x6 \\
        --set dnn_dagger_rounds=6 --set dagger_runs=6 --seed 0

The table in docs/results.md ("The quick profile's page") came from such runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from neuroflock.workflows.evaluate import evaluate, parse_controllers
from neuroflock.workflows.reproduce import profiles, work


def main() -> None:
    """Train and fly one chain-check model; print its line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a fresh folder for the data, model and flight")
    ap.add_argument("--set", action="append", default=[], help="PROFILE_FIELD=INT, repeatable")
    ap.add_argument("--seed", type=int, default=0, help="the model's training seed")
    args = ap.parse_args()
    fields = {}
    for item in args.set:
        key, _, value = item.partition("=")
        fields[key] = type(getattr(profiles.PROFILES["quick"], key))(value)
    profile = dataclasses.replace(profiles.PROFILES["quick"], **fields)
    t0 = time.perf_counter()
    data_cfg = dataclasses.replace(
        profiles.eval_config("basic", profile), runs=profile.data_runs, time=profile.data_time
    )
    names = [("chain-basic-dnn", "dnn", args.seed)]
    (model,), jobs = work.data_and_models(args.out, "basic", data_cfg, names, profile, 1, print)
    t1 = time.perf_counter()
    for job in jobs:
        job()
    t2 = time.perf_counter()
    cfg = dataclasses.replace(profiles.eval_config("basic", profile), runs=profiles.CHAIN_RUNS)
    evaluate(cfg, parse_controllers(f"dnc:{model}"), args.out / "eval")
    t3 = time.perf_counter()
    (row,) = json.loads((args.out / "eval" / "evaluation.json").read_text())["rows"].values()
    print(
        f"{fields} seed {args.seed}: data {t1 - t0:.0f} s, training {t2 - t1:.0f} s, "
        f"flight {t3 - t2:.0f} s; D {row['final_diameter_mean']:.2f}, IC states "
        f"{row['ic_count']}, components {row['components_final_mean']:.2f}"
    )


if __name__ == "__main__":
    main()
