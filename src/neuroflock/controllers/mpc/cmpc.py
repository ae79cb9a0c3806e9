"""Centralized MPC (paper Sec. II-A): each whole flock's plans solved jointly."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from neuroflock.controllers.base import register_controller
from neuroflock.controllers.mpc.objective import (
    PAIR_MODES,
    PAIR_SLOTS,
    SPARSE_FROM,
    Context,
    MPCBase,
    controller_fields,
    take_slots,
)
from neuroflock.controllers.mpc.predator import constant_velocity, pursuit, pursuit_back
from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.planar import Vec, planes
from neuroflock.core.planar import dot as _dot
from neuroflock.core.state import Array, FlockState
from neuroflock.costs.base import (
    CostTerm,
    CostWeights,
    Part,
    Planar,
    World,
    flock_cost,
)
from neuroflock.costs.gradients import slot_sum
from neuroflock.costs.pairs import drift_bound, pair_list
from neuroflock.scenarios import Scenario


@dataclass(frozen=True)
class CMPC(MPCBase):
    """Centralized MPC over each whole flock; costs per flock ``(B,)``.

    The pair terms (separation, collision) run over dense ``(n, n)`` arrays or, in
    large flocks, over neighbour lists of ``pair_slots`` slots per agent rebuilt once
    per control step (``pairs``; :mod:`neuroflock.costs.pairs`). Both give the same
    objective and gradient up to float summation order; a step whose lists overflow
    runs dense.
    """

    name: str = "cmpc"
    pairs: str = "auto"
    """Pair layout, one of :data:`PAIR_MODES`. ``auto`` and ``list`` stay dense when a term
    needs the dense arrays or a cutoff is infinite (``r = inf``); ``list`` says so."""
    sparse_from: int = SPARSE_FROM
    """``auto``: the neighbour lists from this many agents on."""
    pair_slots: int = PAIR_SLOTS
    """Slots K per agent (at most n - 1 are used)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.pairs not in PAIR_MODES:
            raise ConfigError(f"CMPC pairs: one of {', '.join(PAIR_MODES)}, got {self.pairs!r}")
        if self.pair_slots < 1:
            raise ConfigError(f"CMPC pair_slots must be at least 1, got {self.pair_slots}")

    def list_cutoff(self, n: int) -> float | None:
        """The neighbour lists' cutoff (m) for flocks of ``n`` agents, None: dense arrays.

        The largest of the terms' :meth:`~neuroflock.costs.base.CostTerm.pair_cutoff`;
        dense when ``pairs`` (and ``sparse_from``) ask for it, a term needs the dense
        arrays, or a cutoff is not a finite Python number (``r = inf``, a traced weight).
        """
        if self.pairs == "dense" or n < 2 or (self.pairs == "auto" and n < self.sparse_from):
            return None
        w = self.cost_weights
        cuts = [t.pair_cutoff(w) for t in self.terms]
        if all(isinstance(c, int | float) and math.isfinite(c) for c in cuts):
            return float(max(cuts, default=0.0))
        if self.pairs == "list":
            raise ConfigError(
                "CMPC pairs = 'list' needs finite pair cutoffs and terms that take neighbour "
                f"lists, got {dict(zip((t.name for t in self.terms), cuts, strict=True))}"
            )
        return None

    def context(self, state: FlockState, plans: Array | None = None) -> Context:
        """:class:`Context`, with the neighbour lists when :meth:`list_cutoff` gives one.

        The lists hold every pair whose constant-velocity paths come within the cutoff
        plus both agents' drift bounds over the horizon (:mod:`neuroflock.costs.pairs`):
        no admissible plan brings any other pair within the cutoff.
        """
        ctx = super().context(state, plans)
        n = state.pos.shape[1]
        cut = self.list_cutoff(n)
        if cut is None:
            return ctx
        plant = self.plant
        substeps = self.horizon * plant.eta
        # The solver's ball bounds every planned acceleration (the prediction does not clip).
        drift = drift_bound(
            state.vel, dt=plant.dt, substeps=substeps, amax=self.solver.amax, vmax=plant.vmax
        )
        lists = pair_list(
            state.pos, state.vel, cut, drift, substeps * plant.dt, min(self.pair_slots, n - 1)
        )
        return ctx._replace(pairs=lists.idx, pair_mask=lists.mask, pair_count=jnp.max(lists.count))

    def _cost_shape(self, b: int, n: int) -> tuple[int, ...]:
        return (b,)

    def _problem_sum(self, a: Array) -> Array:
        return jnp.sum(a, axis=(0, 2))

    def _predator(self, P: Vec, ctx: Context) -> tuple[Vec, Any]:
        """Predicted predator positions ``(T, B, P)`` and the pursuit rule's tape."""
        pp, pv, _ = ctx.pred
        plant = self.plant
        if self.predator_model == "constant_velocity":
            return constant_velocity(pp, pv, self.horizon, plant.eta * plant.dt), None
        # The rule chases the centroid of the agents at the start of each step.
        cent = tuple(
            jnp.concatenate(
                [jnp.mean(q, axis=-1, keepdims=True)[None], jnp.mean(p[:-1], -1, keepdims=True)]
            )
            for q, p in zip(ctx.p0, P, strict=True)
        )  # (T, B, 1)
        return pursuit(ctx.pred, cent, plant, self.predator_vmax, self.predator_amax)

    def _hand_part(self, term: CostTerm, flock: Planar, w: CostWeights) -> Part | None:
        return term.cmpc(flock, w)

    def _penalty_sum(self, pen: Array) -> Array:
        return jnp.sum(pen, axis=0)

    def _reduce_pairs(self, flock: Planar, G: Vec, pair_w: Array | None) -> Vec:
        if pair_w is None:
            return G
        if flock.pairs is not None:
            # Symmetric lists: the pair (i, j) in i's list carries both halves of i's
            # gradient (its own and j's copy), as a row of the dense matrix does.
            return tuple(g + slot_sum(pair_w * dk) for g, dk in zip(G, flock.diff, strict=True))
        # sum_j w_ij (p_i - p_j) = p_i sum_j w_ij - (w p)_i: a matrix-vector product is
        # cheaper for XLA on CPU than reducing w_ij (p_i - p_j) over j.
        wsum = jnp.sum(pair_w, axis=-1)
        return tuple(
            g + p * wsum - jnp.einsum("tbij,tbj->tbi", pair_w, p)
            for g, p in zip(G, flock.centred, strict=True)
        )

    def _stage_value_and_grad(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
        """Sum over the horizon of J_k ``(B,)`` and its gradient wrt ``P (T, B, n)``."""
        n = P[0].shape[-1]
        # Positions relative to the centroid: the cohesion term's, and better conditioned for
        # the pair terms far from the origin.
        c = tuple(p - jnp.mean(p, axis=-1, keepdims=True) for p in P)
        if ctx.pairs is None:
            # Full (n, n) pair matrices: each unordered pair appears twice.
            diff = tuple(p[..., :, None] - p[..., None, :] for p in c)  # (T, B, n, n)
            mask = ~jnp.eye(n, dtype=bool)
        else:
            # Symmetric neighbour lists: each listed pair appears twice too.
            diff = tuple(p[..., None] - take_slots(p, ctx.pairs) for p in c)  # (T, B, n, K)
            mask = ctx.pair_mask[None]

        def predator() -> tuple[Vec, Any]:
            Q, tape = self._predator(P, ctx)
            if tape is None:
                return Q, None
            return Q, lambda GQ: pursuit_back(
                GQ, tape, n, self.plant, self.predator_vmax, self.predator_amax
            )

        flock = Planar(
            "cmpc",
            P,
            diff=diff,
            d2=_dot(diff, diff),
            mask=mask,
            centred=c,
            nbr=(),
            obstacles=ctx.obstacles,
            target=ctx.target,
            predator=predator,
            pairs=ctx.pairs,
        )
        val = jnp.zeros(P[0].shape[1], P[0].dtype)
        G = tuple(jnp.zeros_like(p) for p in P)
        return self._sum_terms(flock, val, G)

    def reference_cost(self, x: Array, state: FlockState, plans: Array | None = None) -> Array:
        """The same objective from the terms' reference values, ``(B,)``.

        ``x``: ``(T, d, B, n)``. Differentiable with ``jax.grad``: the test oracle. The
        predator is predicted by the same :meth:`_predator` (differentiated by JAX here).
        """
        w = self.cost_weights
        acc = jnp.transpose(x, (0, 2, 3, 1))  # (T, B, n, d)
        ps, _ = self.plant.predict(state.pos, state.vel, acc)  # (T, B, n, d)
        ctx = self.context(state)
        q = jnp.stack(self._predator(planes(ps), ctx)[0], axis=-1)  # (T, B, P, d)

        def one(p: Array, qq: Array, o: Array, g: Array) -> Array:
            return flock_cost(self.terms, p, World(o, qq, g), w)

        per_step = jax.vmap(jax.vmap(one), in_axes=(0, 0, None, None))
        stage = per_step(ps, q, state.obstacles, state.target)  # (T, B)
        return jnp.sum(stage, axis=0) + w.lam * jnp.sum(acc * acc, axis=(0, 2, 3))


@register_controller("cmpc")
def make_cmpc(cfg: RunConfig, scenario: Scenario) -> tuple[CMPC, tuple]:
    """CMPC from ``cfg.cmpc`` for ``scenario``."""
    ctrl = CMPC(**controller_fields(cfg.cmpc, cfg, scenario, (2,)))
    return ctrl, ()
