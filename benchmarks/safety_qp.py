"""Accuracy of the filter's dual QP (``dual_qp`` of the tests' reference filter,
``tests/safety_reference.py``) against the exact 2D solution (its ``exact_qp_2d``), by
iteration count.

Usage: python benchmarks/safety_qp.py [--problems 200]

Random problems of 1-7 linear constraints (rows scaled 0.05-1, the set holding a
point) and the disc of radius amax = 1.5, nominal uniform in [-3, 3]^2, seed 0.
Prints the median, 90th percentile and maximum distance to the exact optimum and the
90th percentile of the largest constraint violation.
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from safety_reference import dual_qp, exact_qp_2d  # the tests' oracle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    qp = jax.jit(partial(dual_qp, amax=1.5), static_argnames="iterations")
    counts = (10, 30, 100, 300, 1000)
    errs: dict[int, list[tuple[float, float]]] = {it: [] for it in counts}
    for _ in range(args.problems):
        m = int(rng.integers(1, 8))
        G = rng.normal(size=(m, 2)) * rng.uniform(0.05, 1.0, (m, 1))
        b = G @ rng.uniform(-1, 1, 2) + rng.uniform(0.0, 0.3, m)
        a0 = rng.uniform(-3, 3, 2)
        exact = exact_qp_2d(a0, G, b, 1.5)
        for it in counts:
            a = np.asarray(qp(jnp.asarray(a0), jnp.asarray(G), jnp.asarray(b), iterations=it))
            errs[it].append((float(np.linalg.norm(a - exact)), float(max(0.0, (G @ a - b).max()))))
    for it, e in errs.items():
        arr = np.array(e)
        print(
            f"{it:>5} iterations  distance median {np.median(arr[:, 0]):.1e}  "
            f"p90 {np.quantile(arr[:, 0], 0.9):.1e}  max {arr[:, 0].max():.1e}  "
            f"violation p90 {np.quantile(arr[:, 1], 0.9):.1e}"
        )


if __name__ == "__main__":
    main()
