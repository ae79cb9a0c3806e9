"""How a large flock comes apart: components over time and the final fragments.

Usage: python studies/fragments.py EVAL [--controller NAME] [--steps 0,100,...] [--top 5]

Reads ``EVAL/<controller>/trajectories.npz`` of a ``neuroflock evaluate`` run and its
scenario's fragmentation radius r (``config.toml``: ``scenario.r``) and prints, per run:

* the number of connected components (agents joined when closer than r, the metric of
  the evaluation's Components column) at the given simulation steps (default: about
  every tenth of the run, and the last);
* the final state's largest component and the next ``--top`` fragments, each as its
  size, the mean distance of its agents from the flock's centroid over the flock's
  largest such distance, and the speed of its mean velocity relative to the largest
  component's [length/time].

A fragment of one agent moving fast is a straggler; thousands of agents drifting at a
few tenths is the flock tearing apart (issue #27, 10,000 agents, docs/results.md).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import numpy as np

from neuroflock.core.metrics import component_labels, components


def fragments(pos: np.ndarray, vel: np.ndarray, r: float, top: int) -> list[tuple]:
    """``(size, radial position, relative speed)`` of the largest component, then of the
    next ``top`` fragments, largest first, for one state ``pos, vel (n, d)``."""
    lab = component_labels(pos, r)
    sizes = np.bincount(lab)
    order = np.argsort(-sizes, kind="stable")
    centre = pos.mean(axis=0)
    rad = np.linalg.norm(pos - centre, axis=1)
    main_v = vel[lab == order[0]].mean(axis=0)
    out = []
    for g in order[: top + 1]:
        idx = lab == g
        rel = float(np.linalg.norm(vel[idx].mean(axis=0) - main_v))
        out.append((int(sizes[g]), float(rad[idx].mean() / rad.max()), rel))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval", type=Path, help="a neuroflock evaluate output folder")
    ap.add_argument("--controller", help="its controller folder (default: the only dnc-*)")
    ap.add_argument("--steps", help="simulation steps to count components at, e.g. 0,500,1002")
    ap.add_argument("--top", type=int, default=5, help="fragments listed after the largest")
    args = ap.parse_args(argv)
    if args.controller:
        folder = args.eval / args.controller
    else:
        found = sorted(p for p in args.eval.glob("dnc-*") if p.is_dir())
        if len(found) != 1:
            names = ", ".join(p.name for p in found) or "none"
            print(f"error: give --controller, {args.eval} holds {names}", file=sys.stderr)
            return 2
        folder = found[0]
    traj, cfg = folder / "trajectories.npz", folder / "config.toml"
    for f in (traj, cfg):
        if not f.is_file():
            print(f"error: {f} not found (an evaluation folder holds it)", file=sys.stderr)
            return 2
    r = float(tomllib.loads(cfg.read_text())["scenario"]["r"])
    with np.load(traj, allow_pickle=False) as z:
        pos, vel = z["pos"], z["vel"]
    runs, steps = pos.shape[:2]
    if args.steps:
        at = [int(s) for s in args.steps.split(",")]
        if any(not 0 <= s < steps for s in at):
            print(f"error: --steps must lie in 0..{steps - 1}", file=sys.stderr)
            return 2
    else:
        at = sorted({*range(0, steps, max(1, steps // 10)), steps - 1})
    print(f"{folder}: {runs} runs of {pos.shape[2]} agents, components at r = {r:g}")
    print("steps " + " ".join(f"{s:>5d}" for s in at))
    for b in range(runs):
        counts = [components(pos[b, s], r) for s in at]
        print(f"run {b:<2d}" + " ".join(f"{c:>5d}" for c in counts))
    print("final fragments: (agents, distance from the centroid / largest, speed vs the largest)")
    for b in range(runs):
        parts = fragments(pos[b, -1], vel[b, -1], r, args.top)
        text = ", ".join(f"({n}, {x:.2f}, {v:.3f})" for n, x, v in parts)
        print(f"run {b:<2d} {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
