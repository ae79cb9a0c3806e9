"""A flocking objective of one's own, in one file: a flock that keeps a given spacing.

Not in the paper. Every pair of agents closer than ``cutoff`` pays for its distance's
deviation from ``spacing``, so neighbours settle near that distance instead of packing
as tight as the collision term allows (a "lattice" flock):

.. math::
    J_{sp}(p) = \\frac{1}{n} \\sum_{i<j} \\big(\\min(|p_{ij}|, c) - s\\big)^2 - (c - s)^2,

zero for pairs beyond the cutoff ``c`` and continuous there, weighted by ``weight``.
The scenario's objective is collision avoidance + this term: no cohesion term, since
the spacing term's pull within the cutoff holds the flock together (with cohesion the
centroid's pull wins and neighbours stay as close as in the collision scenario). Only
the value is written: CMPC and DMPC differentiate it with ``jax.grad`` (the built-in
terms keep their hand gradients).

Use it from the command line by naming this file (docs/scenarios.md)::

    neuroflock simulate spacing --scenario-module examples/spacing.py --controller cmpc \\
        --runs 4 --out runs/spacing
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from neuroflock.core.config import ScenarioConfig
from neuroflock.core.trajectory import Trajectory
from neuroflock.costs.base import CostTerm, CostWeights, World, register_term
from neuroflock.scenarios import Scenario, register_scenario

SPACING = 6.0
"""Desired distance between neighbours (length; the collision threshold dmin is 2)."""
CUTOFF = 8.0
"""Pairs farther apart than this do not interact through the spacing term (length)."""


@dataclass(frozen=True)
class Spacing(CostTerm):
    """Pairs within ``cutoff`` are pulled or pushed towards ``spacing``; ``weight`` 30 makes
    it about as strong, per agent, as collision CMPC's cohesion over a 30-agent flock."""

    name: ClassVar[str] = "spacing"
    spacing: float = SPACING
    cutoff: float = CUTOFF
    weight: float = 30.0

    def value(self, pos: jnp.ndarray, world: World, w: CostWeights) -> jnp.ndarray:
        """``()`` at one configuration ``pos (n, d)``; ``world`` and ``w`` are not needed."""
        n = pos.shape[0]
        off = ~jnp.eye(n, dtype=bool)
        d2 = jnp.sum((pos[:, None, :] - pos[None, :, :]) ** 2, axis=-1)
        # sqrt is not differentiable at 0: the diagonal is masked before it.
        dist = jnp.sqrt(jnp.where(off, d2, 1.0))
        dev = (jnp.minimum(dist, self.cutoff) - self.spacing) ** 2
        dev = dev - (self.cutoff - self.spacing) ** 2
        # Each unordered pair appears twice in the (n, n) matrix.
        return self.weight * 0.5 * jnp.sum(jnp.where(off, dev, 0.0)) / n


def spacing_metrics(traj: Trajectory, cfg: ScenarioConfig) -> dict[str, float]:
    """Nearest-neighbour distance at the last state: mean over agents and runs, and the
    mean absolute deviation from ``SPACING`` (length)."""
    pos = np.asarray(traj.pos[:, -1], dtype=np.float64)  # (B, n, d)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
    nearest = d.min(axis=-1)
    return {
        "nn_distance_mean": float(nearest.mean()),
        "spacing_error": float(np.abs(nearest - SPACING).mean()),
    }


register_term(Spacing())
SCENARIO = register_scenario(
    Scenario(
        "spacing",
        2,
        terms=("collision", "spacing"),
        metrics=spacing_metrics,
        description="flocking at a given spacing (examples/spacing.py, not in the paper)",
    )
)
