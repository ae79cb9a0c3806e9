"""What CMPC and DMPC share: the carry, the control step's context, the fields, and the
objective's value with its hand-derived gradient (the terms' parts summed, one joint
penalty of the constraint terms, the pair weights reduced once), then the solve."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from neuroflock.controllers.mpc.rollout import rollback, rollout, warm_start
from neuroflock.controllers.solver import SolverSettings, autodiff, solve
from neuroflock.core.config import GRADIENTS, MPCConfig, RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.planar import Vec, planes
from neuroflock.core.planar import add as _add
from neuroflock.core.planar import dot as _dot
from neuroflock.core.state import Array, FlockState
from neuroflock.costs import terms
from neuroflock.costs.base import (
    CostTerm,
    CostWeights,
    Part,
    Planar,
    fallback_cmpc,
    fallback_dmpc,
    resolve_terms,
)
from neuroflock.plants.point_mass import PointMass
from neuroflock.scenarios import Scenario

PAIR_MODES: tuple[str, ...] = ("auto", "dense", "list")
"""CMPC's pair layout: ``dense`` ``(n, n)`` arrays every iteration, ``list`` neighbour
lists rebuilt once per control step (:mod:`neuroflock.costs.pairs`), ``auto`` the lists
from :data:`SPARSE_FROM` agents on."""
SPARSE_FROM: int = 128
"""``auto``: flocks of at least this many agents use neighbour lists. Below it the dense
arrays are as fast (docs/mpc.md, "Large flocks") and keep the 30-agent results and the
golden closed loops bit for bit."""
PAIR_SLOTS: int = 32
"""Neighbour-list slots K per agent: at most 25 candidates per agent were seen over
closed loops of 300 and 1000 agents (basic, collision, predator; 100 time units,
docs/mpc.md "Large flocks"). A control step in which some agent has more runs on the
dense arrays instead, so no pair is ever dropped (``MPCCarry.pair_count`` tells)."""


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MPCCarry:
    """Carried between control steps: the last solution and solver diagnostics.

    ``x``: the acceleration sequences ``(T, d, B, n)`` (length / time^2);
    ``cost``: final objective per problem (CMPC ``(B,)``; DMPC ``(B, n)``);
    ``iterations``: iterations the solver ran in the last control step;
    ``pair_count``: CMPC on neighbour lists: the most pair candidates of any agent in
    the last control step (int32 scalar; above the list's slots that step ran the dense
    pair path); 0 on the dense path and for DMPC.
    """

    x: Array
    cost: Array
    iterations: Array
    pair_count: Array


class Context(NamedTuple):
    """Everything one control step's objective needs, in the planar layout.

    ``p0``, ``v0``: agents now, ``(B, n)`` per component; ``pred``: the predator's
    position, velocity and last acceleration, ``(B, P)`` per component (P = 0 or 1);
    ``obstacles``: ``(B, M, 6)``; ``target``: ``(B,)`` per component; ``nbr``: DMPC's
    neighbours predicted at constant velocity, ``(T, B, n, N)`` per component (empty
    for CMPC); ``nbr_mask``: DMPC's ``(B, n, N)`` neighbour mask; ``pred_path``: DMPC's
    predicted predator, each agent's own, ``(T, B, n, P)`` per component (empty for
    CMPC, which predicts it from the plans). CMPC on neighbour lists: ``pairs``
    ``(B, n, K)`` agent indices, ``pair_mask`` ``(B, n, K)`` and ``pair_count``, the
    most candidates of any agent (int32 scalar); None on the dense path.
    """

    p0: Vec
    v0: Vec
    pred: tuple[Vec, Vec, Vec]
    obstacles: Array
    target: Vec
    nbr: Vec
    nbr_mask: Array | None = None
    pred_path: Vec = ()
    pairs: Array | None = None
    pair_mask: Array | None = None
    pair_count: Array | None = None


def take_slots(p: Array, idx: Array) -> Array:
    """``p (T, B, n)`` at every agent's list slots ``idx (B, n, K)``: ``(T, B, n, K)``.

    One flat gather per control step of the horizon (cheaper on CPU than a batched one).
    """
    t, b, n = p.shape
    flat = (idx + n * jnp.arange(b, dtype=idx.dtype)[:, None, None]).reshape(-1)
    return p.reshape(t, b * n)[:, flat].reshape(t, *idx.shape)


def with_separation(names: tuple[str, ...], separation_all: bool) -> tuple[str, ...]:
    """``names`` with "separation" after "cohesion" when ``separation_all`` asks for it."""
    if not separation_all or "separation" in names:
        return names
    at = names.index("cohesion") + 1 if "cohesion" in names else 0
    return (*names[:at], "separation", *names[at:])


@dataclass(frozen=True)
class MPCBase:
    """Fields and helpers shared by CMPC and DMPC (hashable static config)."""

    plant: PointMass
    """Prediction model (the point mass, whatever plant flies the agents)."""
    scenario: Scenario
    weights: CostWeights
    horizon: int
    solver: SolverSettings
    warm_start: bool
    gradient: str = "analytic"
    """``analytic`` (hand-derived, fast) or ``autodiff`` (``jax.vjp`` of the reference)."""
    cohesion: float = 1.0
    """Weight of J_cohes: 1 in every paper objective (0 makes CMPC separable: tests)."""
    separation_all: bool = False
    """Keep J1's ``omega J_sep`` in J2-J4 too (paper Eq. 10b-d drop it)."""
    terms: tuple[CostTerm, ...] = ()
    """The objective's terms; empty: resolved at construction from ``scenario.terms``
    (plus "separation" when ``separation_all``)."""
    predator_model: str = "pursuit"
    """The predator inside the prediction: ``pursuit`` (its rule, chasing the centroid:
    CMPC the flock's, DMPC the one each agent senses) or ``constant_velocity``."""
    predator_vmax: float = 2.5
    """The predator's speed bound (m / time): fp times the agents'."""
    predator_amax: float = 1.875
    """The predator's acceleration bound (m / time^2): fp times the agents'."""

    def __post_init__(self) -> None:
        if not self.terms:
            names = with_separation(tuple(self.scenario.terms), self.separation_all)
            object.__setattr__(self, "terms", resolve_terms(names))

    @property
    def cost_weights(self) -> CostWeights:
        """The weights the terms see (the controller's cohesion weight included)."""
        return dataclasses.replace(self.weights, cohesion=self.cohesion)

    def init(self, params: Any, state: FlockState) -> MPCCarry:
        b, n, d = state.pos.shape
        return MPCCarry(
            jnp.zeros((self.horizon, d, b, n), state.pos.dtype),
            jnp.zeros(self._cost_shape(b, n), state.pos.dtype),
            jnp.array(0),
            jnp.array(0, jnp.int32),
        )

    def _cost_shape(self, b: int, n: int) -> tuple[int, ...]:
        raise NotImplementedError

    def context(self, state: FlockState, plans: Array | None = None) -> Context:
        """The control step's :class:`Context` of ``state`` (``plans``: DMPC only)."""
        return Context(
            p0=planes(state.pos),
            v0=planes(state.vel),
            pred=(planes(state.pred_pos), planes(state.pred_vel), planes(state.pred_acc)),
            obstacles=state.obstacles,
            target=planes(state.target),
            nbr=(),
        )

    def value_and_grad(self, x: Array, ctx: Context) -> tuple[Array, Array]:
        """Per-problem objective of ``x (T, d, B, n)`` and its gradient (hand-derived)."""
        acc = tuple(x[:, k] for k in range(x.shape[1]))
        P, tape = rollout(ctx.p0, ctx.v0, acc, self.plant)
        val, G = self._stage_value_and_grad(P, ctx)
        g = rollback(G, tape, self.plant)
        lam = self.weights.lam
        effort = _dot(acc, acc)
        grad = jnp.stack([gk + 2.0 * lam * ak for gk, ak in zip(g, acc, strict=True)], axis=1)
        return val + lam * self._problem_sum(effort), grad

    def _term_parts(self, flock: Planar) -> list[Part]:
        """Every term's contribution: its hand gradient, else ``jax.vjp`` of its reference."""
        w = self.cost_weights
        hand = self._hand_part
        fallback = fallback_cmpc if flock.layout == "cmpc" else fallback_dmpc
        return [hand(t, flock, w) or fallback(t, flock, w) for t in self.terms]

    def _sum_terms(self, flock: Planar, val: Array, G: Vec) -> tuple[Array, Vec]:
        """Sum the terms' parts: additive values, one joint penalty of the constraint terms.

        Returns the value and the gradient wrt ``P``; all pair weights are summed and
        reduced once (:meth:`_reduce_pairs`). The order of the sums is that of
        the hand-written objective before terms existed (the same float round-off): the
        penalty and its gradient enter at the last constraint term, the pair reduction
        right after, later additive gradients after that.
        """
        parts = self._term_parts(flock)
        cons = [i for i, t in enumerate(self.terms) if t.constraint]
        last = cons[-1] if cons else len(parts)
        pair_w = None
        late: list[Vec] = []
        for i, (t, part) in enumerate(zip(self.terms, parts, strict=True)):
            if part.pair_w is not None and not t.constraint:
                pair_w = part.pair_w if pair_w is None else pair_w + part.pair_w
            if t.constraint:
                if i == last:
                    val, G, pair_w = self._penalty(flock, val, G, pair_w, cons, parts)
                continue
            val = val + part.value
            if part.grad is not None:
                if i < last:
                    G = _add(G, part.grad)
                else:
                    late.append(part.grad)
        G = self._reduce_pairs(flock, G, pair_w)
        for g in late:
            G = _add(G, g)
        return val, G

    def _penalty(
        self, flock: Planar, val: Array, G: Vec, pair_w: Array | None, cons: list, parts: list
    ) -> tuple[Array, Vec, Array | None]:
        """``rho P(s)`` of the constraint parts' summed squared violations ``s``, and its
        gradient: ``k ds`` on P, ``k`` times their pair weights, ``back(k)``."""
        w = self.weights
        s = None
        wv = None
        ds: Vec = tuple(jnp.zeros_like(p) for p in flock.P)
        for i in cons:
            part = parts[i]
            s = part.value if s is None else s + part.value
            if part.pair_w is not None:
                wv = part.pair_w if wv is None else wv + part.pair_w
            if part.grad is not None:
                ds = _add(ds, part.grad)
        pen, slope = terms.penalty_slope(s, w.penalty_form)
        val = val + w.rho * self._penalty_sum(pen)
        k = w.rho * slope[..., None] if flock.layout == "cmpc" else w.rho * slope
        if wv is not None:
            wv = k[..., None] * wv
            pair_w = wv if pair_w is None else pair_w + wv
        G = tuple(g + k * d for g, d in zip(G, ds, strict=True))
        for i in cons:
            if parts[i].back is not None:
                G = _add(G, parts[i].back(k))
        return val, G, pair_w

    def _hand_part(self, term: CostTerm, flock: Planar, w: CostWeights) -> Part | None:
        raise NotImplementedError

    def _penalty_sum(self, pen: Array) -> Array:
        raise NotImplementedError

    def _reduce_pairs(self, flock: Planar, G: Vec, pair_w: Array | None) -> Vec:
        raise NotImplementedError

    def _stage_value_and_grad(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
        raise NotImplementedError

    def _problem_sum(self, a: Array) -> Array:
        raise NotImplementedError

    def reference_cost(self, x: Array, state: FlockState, plans: Array | None = None) -> Array:
        raise NotImplementedError

    def step(self, params: Any, state: FlockState, carry: MPCCarry) -> tuple[Array, MPCCarry]:
        """Solve this control step's problems; the first accelerations ``(B, n, d)``."""
        shifted = warm_start(carry.x)
        x0 = shifted if self.warm_start else jnp.zeros_like(carry.x)
        count = jnp.array(0, jnp.int32)
        if self.gradient == "autodiff":
            sol = solve(autodiff(lambda x: self.reference_cost(x, state, shifted)), x0, self.solver)
        else:
            ctx = self.context(state, shifted)

            def run(c: Context) -> Any:
                return solve(lambda x: self.value_and_grad(x, c), x0, self.solver)

            if ctx.pairs is None:
                sol = run(ctx)
            else:
                # An overflowing list would miss pairs: that step runs on the dense arrays
                # (a real branch: the predicate is one scalar for all flocks).
                dense = ctx._replace(pairs=None, pair_mask=None, pair_count=None)
                over = ctx.pair_count > ctx.pairs.shape[-1]
                sol = jax.lax.cond(over, lambda: run(dense), lambda: run(ctx))
                count = ctx.pair_count
        acc = jnp.transpose(sol.x[0], (1, 2, 0))
        return acc, MPCCarry(sol.x, sol.cost, sol.iterations, count)


def cost_weights(m: MPCConfig, cfg: RunConfig) -> CostWeights:
    """The objective's weights from an MPC config and the scenario's thresholds."""
    return CostWeights(
        omega=m.omega,
        r=m.r,
        smooth_cutoff=m.smooth_cutoff,
        rho=m.rho,
        penalty_form=m.penalty_form,
        omega_t=m.omega_t,
        lam=m.lam,
        dmin=cfg.scenario.dmin,
        dpred_min=cfg.scenario.dpred_min,
    )


def controller_fields(
    m: MPCConfig, cfg: RunConfig, scenario: Scenario, problem_axes: tuple
) -> dict:
    """The fields CMPC and DMPC share, from an MPC config section ``m`` of ``cfg``;
    ``problem_axes``: the solver's axes of one problem in ``x (T, d, B, n)``."""
    if m.gradient not in GRADIENTS:  # a config built in Python and never validated
        raise ConfigError(f"gradient must be one of {', '.join(GRADIENTS)}, got {m.gradient!r}")
    p = cfg.plant
    # MPC predicts with the point mass even when another plant flies the agents.
    plant = PointMass(dim=scenario.dim, dt=p.dt, eta=p.eta, vmax=p.vmax, amax=p.amax)
    solver = SolverSettings(
        rule=m.rule,
        iterations=m.iterations,
        step=m.step,
        decay=m.decay,
        tol=m.tol,
        amax=p.amax,
        vector_axis=1,
        problem_axes=problem_axes,
    )
    f = cfg.scenario.predator_factor
    return dict(
        plant=plant,
        scenario=scenario,
        weights=cost_weights(m, cfg),
        horizon=m.horizon,
        solver=solver,
        warm_start=m.warm_start,
        gradient=m.gradient,
        separation_all=m.separation_all,
        predator_model=m.predator_model,
        predator_vmax=f * p.vmax,
        predator_amax=f * p.amax,
    )
