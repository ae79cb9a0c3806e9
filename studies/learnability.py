"""How well can a local controller imitate a dataset's labels?

Generates (or reuses) a small CMPC dataset with the given config overrides, then
prints for it:

- the closed-loop quality of the teacher (final diameter, VC, IC states);
- ``R2 global``: ridge regression of the labels on each agent's offsets from the
  flock's centroid and mean velocity (global information no DNC sees) -- low values
  mean the labels are not a smooth function of the state at all;
- ``R2 local``: ridge regression on the DNC's own (relative) features;
- ``DNN val nMSE``: a short training of the paper's DNN with the ``reproduce`` paper
  profile's ``[train]`` settings (lr 1e-3, cosine), validation loss in normalised
  units (1 = predicting the mean).

Usage::

    python studies/learnability.py --runs 12 --set cmpc.warm_start=false \
        --set cmpc.iterations=100 --out /tmp/learn/cold100
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np


def ridge_r2(x: np.ndarray, y: np.ndarray, train: np.ndarray, lam: float = 1e-3) -> float:
    """R^2 on held-out rows (``~train``) of a ridge fit with a bias column."""
    x = np.concatenate([x, np.ones((x.shape[0], 1), x.dtype)], axis=1).astype(np.float64)
    mu, sd = x[train].mean(0), x[train].std(0) + 1e-9
    sd[-1], mu[-1] = 1.0, 0.0
    z = (x - mu) / sd
    a = z[train].T @ z[train] + lam * len(z[train]) * np.eye(z.shape[1])
    w = np.linalg.solve(a, z[train].T @ y[train])
    res = y[~train] - z[~train] @ w
    return float(1 - res.var(0).sum() / y[~train].var(0).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="basic")
    ap.add_argument("--runs", type=int, default=12)
    ap.add_argument("--time", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", required=True, help="dataset folder (reused if complete)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--skip-from", type=int, default=0, help="ignore control steps before")
    args = ap.parse_args()

    from neuroflock.core.config import RunConfig, override, validate
    from neuroflock.spatial.metrics import diameter, velocity_convergence
    from neuroflock.workflows.dataset.generation import generate
    from neuroflock.workflows.dataset.reader import open_dataset
    from neuroflock.workflows.reproduce.profiles import load_profile
    from neuroflock.workflows.train.fit import fit, split_runs

    cfg = RunConfig()
    cfg = override(
        cfg,
        {
            "scenario.name": args.scenario,
            "runs": args.runs,
            "time": args.time,
            "seed": args.seed,
            **dict(s.split("=", 1) for s in args.set),
        },
    )
    cfg = validate(cfg)
    t0 = time.perf_counter()
    generate(cfg, args.out, chunk_runs=max(1, args.runs // args.workers), workers=args.workers)
    gen_s = time.perf_counter() - t0
    ds = open_dataset(Path(args.out))
    pos, vel = np.asarray(ds.pos), np.asarray(ds.vel)
    lab, feat = np.asarray(ds.labels), np.asarray(ds.features)
    k = lab.shape[1]
    dmin = cfg.scenario.dmin
    d_fin = np.asarray(diameter(pos[:, -1]))
    vc_fin = np.asarray(velocity_convergence(vel[:, -1]))
    gaps = np.linalg.norm(pos[:, :, :, None] - pos[:, :, None], axis=-1)
    n = pos.shape[2]
    gaps[..., np.arange(n), np.arange(n)] = np.inf
    ic = float(np.mean(gaps.min(axis=(-1, -2)) < dmin))
    print(
        f"teacher: D {d_fin.mean():.2f} +- {d_fin.std():.2f}  VC {vc_fin.mean():.4f}  "
        f"IC states {100 * ic:.2f}%  min gap {gaps.min():.2f}  label SD "
        f"{lab[:, args.skip_from :].std():.4f}  ({gen_s:.0f} s)"
    )
    s = slice(args.skip_from, k)
    p, v = pos[:, :k][:, s], vel[:, :k][:, s]
    glob = np.concatenate([p - p.mean(2, keepdims=True), v - v.mean(2, keepdims=True)], -1)
    tr_runs, _ = split_runs(args.runs, 0.25, 0)
    mask = np.zeros(args.runs, bool)
    mask[tr_runs] = True
    rows = np.broadcast_to(mask[:, None, None], glob.shape[:3]).reshape(-1)
    y = lab[:, s].reshape(-1, lab.shape[-1]).astype(np.float64)
    r2g = ridge_r2(glob.reshape(-1, glob.shape[-1]), y, rows)
    r2l = ridge_r2(feat[:, s].reshape(-1, feat.shape[-1]), y, rows)
    tcfg = dataclasses.replace(
        load_profile("paper").train, epochs=args.epochs, patience=args.epochs, val_fraction=0.25
    )
    model = fit(feat[:, s], lab[:, s], ds.meta, tcfg, progress=False)
    m = model.meta["metrics"]
    print(
        f"R2 global {r2g:.3f}  R2 local {r2l:.3f}  DNN val nMSE {m['val_loss']:.3f} "
        f"({m['epochs']} epochs, {m['wall_seconds']:.0f} s)"
    )


if __name__ == "__main__":
    main()
