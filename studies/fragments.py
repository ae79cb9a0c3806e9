"""How a large flock comes apart: components over time and the final fragments.

Usage: python studies/fragments.py EVAL [--controller NAME] [--steps 0,100,...] [--top 5]
       [--plot FILE.png]

Reads ``EVAL/<controller>/trajectories.npz`` of a ``neuroflock evaluate`` run and its
scenario's fragmentation radius r (``config.toml``: ``scenario.r``) and prints, per run:

* the number of connected components (agents joined when closer than r, the metric of
  the evaluation's Components column) at the given simulation steps (default: about
  every tenth of the run, and the last);
* how the flock is packed at those steps: the median distance of an agent to its
  nearest neighbour, and the fill, the area (2D; volume in 3D) that the agents would
  cover packed at that spacing (hexagonal cells; face-centred cubic in 3D) over their
  convex hull's: 1 is a flock packed without holes, well under 1 a flock locally as
  tight but full of voids (a seeded initial state, whose nearest neighbours sit
  closer than a lattice's at the same density, reads about 0.3);
* the final state's largest component and the next ``--top`` fragments, each as its
  size, the mean distance of its agents from the flock's centroid over the flock's
  largest such distance, and the speed of its mean velocity relative to the largest
  component's [length/time].

A fragment of one agent moving fast is a straggler; thousands of agents drifting at a
few tenths is the flock tearing apart (issue #27, 10,000 agents, docs/results.md).
``--plot`` draws run 0's agents at the given steps (2D only).
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from neuroflock.spatial.metrics import component_labels, components

_CELL = {2: math.sqrt(3.0) / 2.0, 3: 1.0 / math.sqrt(2.0)}
"""Area (volume) per agent of a hexagonal (face-centred cubic) packing of unit spacing."""


def packing(pos: np.ndarray) -> tuple[float, float]:
    """``(median nearest-neighbour distance [length], fill)`` of one state ``pos (n, d)``,
    ``n > d``: fill is ``n`` cells of a lattice at that spacing over the convex hull's
    area (volume)."""
    n, d = pos.shape
    dist = cKDTree(pos).query(pos, k=2)[0][:, 1]
    spacing = float(np.median(dist))
    return spacing, n * _CELL[d] * spacing**d / ConvexHull(pos).volume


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
    ap.add_argument("--plot", type=Path, help="draw run 0 at the steps into this PNG (2D)")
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
    print("packing: median nearest-neighbour distance / fill (1 = no voids)")
    for b in range(runs):
        packed = [packing(pos[b, s]) for s in at]
        print(f"run {b:<2d}" + " ".join(f" {g:.2f}/{f:.2f}" for g, f in packed))
    print("final fragments: (agents, distance from the centroid / largest, speed vs the largest)")
    for b in range(runs):
        parts = fragments(pos[b, -1], vel[b, -1], r, args.top)
        text = ", ".join(f"({n}, {x:.2f}, {v:.3f})" for n, x, v in parts)
        print(f"run {b:<2d} {text}")
    if args.plot:
        if pos.shape[3] != 2:
            print("error: --plot draws 2D flocks only", file=sys.stderr)
            return 2
        _plot(pos[0], at, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _plot(pos: np.ndarray, at: list[int], out: Path) -> None:
    """Run 0's agents ``pos (steps, n, 2)`` at the steps ``at``, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(at), figsize=(3.2 * len(at), 3.4), squeeze=False)
    for ax, s in zip(axes[0], at, strict=True):
        ax.scatter(pos[s, :, 0], pos[s, :, 1], s=0.2, linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(f"step {s}")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
