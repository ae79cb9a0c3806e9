"""Fine-tune a trained DNC by DAgger rounds flown under perturbations (issue #29).

The learner flies each round's new flocks with noisy, delayed, lossy sensing (and,
if asked, actuation noise and wind) and is retrained on what it sensed, with CMPC's
labels of the true states; the aggregate starts from the model's own dataset (its
first-fit split is kept, its earlier DAgger rounds are not: they are not on disk).
Rounds are kept in OUT/dagger/ and reused when run again (a killed run resumes).

    python studies/robust_dagger.py MODEL DATASET OUT --rounds 20 --runs 10 \
        --perturb pos_noise=0.2,vel_noise=0.2,delay=1,dropout=0.1

``--perturb ''`` runs the same fine-tuning without perturbations (the control).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from neuroflock.core.config import PerturbConfig
from neuroflock.learning.modelio import load_model, shipped_models
from neuroflock.workflows.dagger import dagger
from neuroflock.workflows.dataset.reader import open_dataset
from neuroflock.workflows.train.config import TrainConfig
from neuroflock.workflows.train.recipe import parse_perturb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="model folder or a shipped name (basic-dnn)")
    ap.add_argument("dataset", help="the model's dataset (neuroflock generate ...)")
    ap.add_argument("out")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--epochs", type=int, default=2, help="epochs per retraining")
    ap.add_argument("--lr", type=float, help="learning rate (default: the model's own)")
    ap.add_argument("--perturb", default="pos_noise=0.2,vel_noise=0.2,delay=1,dropout=0.1")
    args = ap.parse_args()
    model = load_model(shipped_models().get(args.model, args.model))
    ds = open_dataset(args.dataset)
    base = ds.labels.shape[0]
    data = dict(model.meta["data"])
    # The first fit's split of the dataset's own runs; later indices were DAgger runs.
    data["train_runs"] = [r for r in data["train_runs"] if r < base]
    data["val_runs"] = [r for r in data["val_runs"] if r < base]
    model = dataclasses.replace(model, meta={**model.meta, "data": data})
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in model.meta["training"].items() if k in fields})
    if args.lr is not None:
        cfg = dataclasses.replace(cfg, lr=args.lr)
    perturb = parse_perturb(args.perturb) if args.perturb else PerturbConfig()
    meta = dict(ds.meta, encoding=model.encoding)
    t0 = time.perf_counter()
    dagger(
        model,
        ds,
        cfg,
        args.out,
        rounds=args.rounds,
        runs=args.runs,
        epochs=args.epochs,
        meta=meta,
        perturb=perturb,
    )
    print(f"wrote {args.out} in {(time.perf_counter() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()
