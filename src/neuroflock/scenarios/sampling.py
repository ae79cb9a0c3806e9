"""Seeded, recoverable initial states (SPEC section 2).

Agents are placed one at a time; an agent that lands closer than the safe distance
to one already placed is redrawn alone (redrawing the whole flock almost never
succeeds at n = 30). A uniform grid of cells of the safe distance's size makes each
check O(1), so 10,000 agents take well under a second.

The safe distance is dmin plus the distance two agents need to cancel their largest
possible closing speed with both braking at amax: ``dmin + vrel^2 / (4 amax)``,
where ``vrel`` is the largest initial relative speed. Such a pair can always avoid
a collision, which is what the paper calls recoverable.
"""

from __future__ import annotations

import math

import numpy as np

from neuroflock.core.errors import ConfigError


def safe_distance(dmin: float, amax: float, vel_low: float, vel_high: float, dim: int) -> float:
    """Smallest initial spacing that keeps a pair recoverable (length)."""
    vrel = (vel_high - vel_low) * math.sqrt(dim)
    return dmin + vrel * vrel / (4.0 * amax)


def run_rng(seed: int, run: int) -> np.random.Generator:
    """The generator of run ``run`` under ``seed``: independent of the batch it sits in."""
    return np.random.default_rng([int(seed), int(run)])


def sample_positions(
    rng: np.random.Generator,
    n: int,
    dim: int,
    side: float,
    spacing: float,
    max_redraws: int = 1000,
) -> np.ndarray:
    """``n`` points uniform in ``[-side/2, side/2]^dim``, pairwise at least ``spacing`` apart.

    Returns ``(n, dim)`` float64. Raises ConfigError if an agent cannot be placed in
    ``max_redraws`` draws (the box is too crowded for this spacing).
    """
    half = side / 2.0
    cell = spacing
    grid: dict[tuple[int, ...], list[int]] = {}
    out = np.empty((n, dim))
    offsets = np.array(np.meshgrid(*[[-1, 0, 1]] * dim, indexing="ij")).reshape(dim, -1).T
    s2 = spacing * spacing
    for i in range(n):
        for _ in range(max_redraws):
            p = rng.uniform(-half, half, size=dim)
            c = np.floor(p / cell).astype(int)
            ok = True
            for off in offsets:
                for j in grid.get(tuple(c + off), ()):
                    if np.sum((out[j] - p) ** 2) < s2:
                        ok = False
                        break
                if not ok:
                    break
            if ok:
                out[i] = p
                grid.setdefault(tuple(c), []).append(i)
                break
        else:
            raise ConfigError(
                f"cannot place agent {i + 1} of {n} at spacing {spacing:.3g} in a box of side "
                f"{side:.3g} after {max_redraws} draws: use fewer agents or a larger box"
            )
    return out


def sample_velocities(
    rng: np.random.Generator, n: int, dim: int, low: float, high: float
) -> np.ndarray:
    """``(n, dim)`` velocities, each component uniform in ``[low, high]``."""
    return rng.uniform(low, high, size=(n, dim))
