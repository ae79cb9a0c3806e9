"""Reynolds boids over the N nearest neighbours: the rule-based baseline.

Each agent i with neighbours N_i (its N nearest) applies

.. math::
   a_i = w_s \\sum_{j \\in N_i} \\frac{p_i - p_j}{|p_{ij}|^2}
       + w_c \\Big(\\frac{1}{N}\\sum_{j \\in N_i} p_j - p_i\\Big)
       + w_a \\Big(\\frac{1}{N}\\sum_{j \\in N_i} v_j - v_i\\Big),

bounded in norm by amax (by the runner). Fully distributed and symmetric: the same
rule on local information only.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from neuroflock.controllers.base import register_controller
from neuroflock.core.config import RunConfig
from neuroflock.core.state import Array, FlockState
from neuroflock.scenarios import Scenario
from neuroflock.spatial.neighbors import gather, knn


@dataclass(frozen=True)
class Reynolds:
    """Separation, cohesion and alignment over the ``neighbors`` nearest agents."""

    # No defaults here: ReynoldsConfig is the one source of defaults.
    neighbors: int
    separation: float
    cohesion: float
    alignment: float
    name: str = "reynolds"
    rows: int = 0
    """Command only each flock's first ``rows`` agents (0: all), ``(B, rows, d)``: a
    local view's observer (``controllers/perturb.py``; see ``DNC.rows``)."""

    def init(self, params: tuple, state: FlockState) -> tuple:
        return ()

    def step(self, params: tuple, state: FlockState, carry: tuple) -> tuple[Array, tuple]:
        q = min(self.rows, state.agents) if self.rows else state.agents
        idx = knn(state.pos, self.neighbors, q)  # (B, q, N), among all n agents
        pos, vel = state.pos[:, :q], state.vel[:, :q]
        npos = gather(state.pos, idx)  # (B, q, N, d)
        nvel = gather(state.vel, idx)
        rel = pos[:, :, None, :] - npos
        d2 = jnp.maximum(jnp.sum(rel * rel, axis=-1, keepdims=True), 1e-6)
        sep = jnp.sum(rel / d2, axis=2)
        coh = jnp.mean(npos, axis=2) - pos
        ali = jnp.mean(nvel, axis=2) - vel
        acc = self.separation * sep + self.cohesion * coh + self.alignment * ali
        return acc, carry


@register_controller("reynolds")
def _make_reynolds(cfg: RunConfig, scenario: Scenario) -> tuple[Reynolds, tuple]:
    """Reynolds from ``cfg.reynolds``; N is clamped to n - 1 in flocks of n <= N agents.

    The rules are means and sums over whatever neighbours an agent has, so a small
    flock's agents simply use all their n - 1 others (no agent has more).
    """
    r = cfg.reynolds
    neighbors = min(r.neighbors, cfg.scenario.agents - 1)
    return Reynolds(neighbors, r.separation, r.cohesion, r.alignment), ()
