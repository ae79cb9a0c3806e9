r"""Centralized and distributed MPC (paper Sec. II-A, Eq. 5-8, 10; SPEC section 3).

**CMPC** optimises all agents' acceleration sequences of each flock jointly against the
flock-wide objective (the sum of the scenario's cost terms, :mod:`neuroflock.costs`),
predicting the agents with the
point-mass model and the predator with its known pursuit rule (or constant velocity).
**DMPC** gives every agent its own problem over its own sequence and its N nearest
neighbours, predicted at zero acceleration (constant velocity), and the predator by
the same pursuit rule chasing the centroid the agent senses; all agents' problems of
all flocks are solved at once.

.. math::
    \min_{|a(k+t|k)| \le \bar a} \sum_{t=1}^{T} J(p(k+t \mid k))
        + \lambda \sum_{t=0}^{T-1} \|a(k+t \mid k)\|^2

Both solve by projected gradient descent (:mod:`neuroflock.controllers.solver`),
warm-started from the previous solution shifted by one control step (the last step
repeated).

Implementation (why it is fast):

- positions, velocities and accelerations are stored as one plane per spatial
  component (``x`` and ``y`` arrays of shape ``(T, B, n)``, not ``(T, B, n, 2)``
  pairs), so every pairwise quantity is a dense ``(T, B, n, n)`` array vectorised
  along agents; in large flocks (:data:`SPARSE_FROM` agents on) CMPC's pair terms run
  over ``(T, B, n, K)`` neighbour lists instead, built once per control step
  (:mod:`neuroflock.costs.pairs`: every pair any admissible plan can bring within the
  terms' cutoff), and a step whose lists overflow runs on the dense arrays;
- the prediction is a ``lax.scan`` over the T control steps with the eta time steps
  unrolled inside (XLA on CPU compiles an unrolled, stacked horizon several times
  slower);
- the gradient is derived by hand: the stage costs' analytic gradients, then a reverse
  sweep through the bounded double integrator (and, for CMPC's pursuing predator,
  through its rule); pair-term gradients are summed into one weight matrix ``w`` and
  applied as ``p_i sum_j w_ij - (w p)_i`` (a matrix-vector product, cheaper for XLA on
  CPU than reducing ``w_ij (p_i - p_j)`` over ``j``, and insensitive to its YNNPACK
  fusions). ``jax.grad`` of the reference objective
  (the cost terms of :mod:`neuroflock.costs`) is the test oracle (``tests/test_mpc.py``) and
  the ``gradient = "autodiff"`` option.

The decision variable ``x`` of both controllers is ``(T, d, B, n)``: control step,
component, flock, agent (the horizon leads: it is scanned over). CMPC has one problem
per flock (costs ``(B,)``); DMPC one per agent (costs ``(B, n)``). The prediction omits
the plant's acceleration bound: the solver keeps every acceleration inside the amax
ball, where the bound is the identity.

The open choices (r, separation in J2-J4, penalty form, solver rule, step, decay,
iterations) are calibrated in closed loop; the values and one-line reasons are in the
field docstrings of :class:`neuroflock.core.config.MPCConfig`, the measurements in
``docs/mpc.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from neuroflock.controllers.base import register_controller
from neuroflock.controllers.solver import SolverSettings, autodiff, solve
from neuroflock.core.config import GRADIENTS, MPCConfig, RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.neighbors import gather, knn
from neuroflock.core.state import Array, FlockState
from neuroflock.costs import terms
from neuroflock.costs.base import (
    FAR,
    CostTerm,
    CostWeights,
    Part,
    Planar,
    World,
    agent_cost,
    agent_map,
    fallback_cmpc,
    fallback_dmpc,
    flock_cost,
    resolve_terms,
)
from neuroflock.costs.pairs import drift_bound, pair_list
from neuroflock.costs.planar import Vec, planes, slot_sum
from neuroflock.costs.planar import add as _add
from neuroflock.costs.planar import dot as _dot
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


def warm_start(x: Array) -> Array:
    """The previous solution ``(T, d, B, n)`` shifted by one control step.

    The applied first step is dropped and the last one repeated.
    """
    return jnp.concatenate([x[1:], x[-1:]], axis=0)


def _speed_bound(u: Vec, vmax: float) -> tuple[Array, Array, Array]:
    """``|u|^2``, whether ``|u| > vmax``, and the factor that rescales ``u`` to the bound."""
    usq = _dot(u, u)
    over = usq > vmax * vmax
    return usq, over, jnp.where(over, vmax * jax.lax.rsqrt(jnp.where(over, usq, 1.0)), 1.0)


def _substeps(p: Vec, v: Vec, a: Vec, dt: float, eta: int, vmax: float) -> tuple:
    """Hold ``a`` for ``eta`` semi-implicit Euler steps; returns ``(p, v, tape)``.

    The tape keeps only the unbounded velocities ``u``: the reverse sweep recomputes the
    rest (cheaper than storing it).
    """
    tape = []
    for _ in range(eta):
        u = tuple(vk + dt * ak for vk, ak in zip(v, a, strict=True))
        scale = _speed_bound(u, vmax)[2]
        v = tuple(uk * scale for uk in u)
        p = tuple(pk + dt * vk for pk, vk in zip(p, v, strict=True))
        tape.append(u)
    return p, v, tape


def _substeps_back(gp: Vec, gv: Vec, tape: list, dt: float, vmax: float) -> tuple[Vec, Vec, Vec]:
    """Reverse sweep of :func:`_substeps`: cotangents of ``(p, v)`` after -> before, and ``a``.

    The speed bound ``v = vmax u / |u|`` (when ``|u| > vmax``) has the symmetric Jacobian
    ``vmax / |u| (I - u u^T / |u|^2)``.
    """
    ga = None
    for u in reversed(tape):
        usq, over, scale = _speed_bound(u, vmax)
        gvp = tuple(gvk + dt * gpk for gvk, gpk in zip(gv, gp, strict=True))
        coef = jnp.where(over, _dot(u, gvp) / jnp.where(over, usq, 1.0), 0.0)
        gv = tuple(scale * (g - coef * uk) for g, uk in zip(gvp, u, strict=True))
        ga = gv if ga is None else _add(ga, gv)
    return gp, gv, tuple(dt * g for g in ga)


def rollout(p0: Vec, v0: Vec, acc: Vec, plant: PointMass) -> tuple[Vec, Any]:
    """Agents' positions at the end of each control step and the reverse-sweep tape.

    A ``lax.scan`` over the horizon: XLA compiles an unrolled, stacked horizon far worse.

    Args:
      p0, v0: ``(..., n)`` per component (length, length / time).
      acc: ``(T, ..., n)`` per component, each vector inside the amax ball.
    Returns:
      ``(P, tape)`` with ``P`` ``(T, ..., n)`` per component.
    """

    def body(c: tuple, a: Vec) -> tuple:
        p, v, tape = _substeps(*c, a, plant.dt, plant.eta, plant.vmax)
        return (p, v), (p, tape)

    _, (P, tape) = jax.lax.scan(body, (p0, v0), acc)
    return P, tape


def rollback(G: Vec, tape: Any, plant: PointMass) -> Vec:
    """Gradient wrt the accelerations ``(T, ..., n)`` given ``G = dC/dP`` ``(T, ..., n)``."""

    def body(c: tuple, inp: tuple) -> tuple:
        gp, gv = c
        g, tp = inp
        gp, gv, ga = _substeps_back(_add(gp, g), gv, tp, plant.dt, plant.vmax)
        return (gp, gv), ga

    zero = tuple(jnp.zeros_like(g[0]) for g in G)
    return jax.lax.scan(body, (zero, zero), (G, tape), reverse=True)[1]


def _constant_velocity(p: Vec, v: Vec, horizon: int, cdt: float) -> Vec:
    """Positions ``(T, ...)`` after each control step at constant velocity, from ``(...)``."""
    steps = cdt * jnp.arange(1, horizon + 1, dtype=p[0].dtype)
    steps = steps.reshape(horizon, *(1,) * p[0].ndim)
    return tuple(pk + steps * vk for pk, vk in zip(p, v, strict=True))


def pursuit(
    pred: tuple[Vec, Vec, Vec], cent: Vec, plant: PointMass, vmax: float, amax: float
) -> tuple[Vec, Any]:
    """The predator's pursuit rule rolled over the horizon, in the planar layout.

    At the start of each control step the predator accelerates at ``amax`` toward the
    centroid it chases (keeping its previous acceleration where the direction has zero
    length), then holds it for the eta substeps of the point mass under its speed
    bound ``vmax``: :func:`neuroflock.scenarios.predator.pursuit_acceleration` and the
    world's step, written per component so CMPC's reverse sweep can run through it
    (``tests/test_mpc.py`` checks the two agree step by step).

    Args:
      pred: the predator's position (m), velocity (m / time) and last acceleration
        (m / time^2), ``(..., P)`` per component (P = 0 or 1).
      cent: the centroid it chases at the start of each control step, ``(T, ..., 1)``
        per component, m.
      plant: the prediction's point mass (``dt``, ``eta``).
      vmax, amax: the predator's speed and acceleration bounds.
    Returns:
      ``(Q, tape)``: positions after each control step ``(T, ..., P)`` per component,
      and the tape :meth:`CMPC._predator_back` pulls back through.
    """

    def body(c: tuple, cen: Vec) -> tuple:
        pp, pv, pa = c
        delta = tuple(ck - q for ck, q in zip(cen, pp, strict=True))
        dsq = _dot(delta, delta)
        nz = dsq > 1e-12
        inv = jax.lax.rsqrt(jnp.where(nz, dsq, 1.0))
        a = tuple(jnp.where(nz, amax * dk * inv, ak) for dk, ak in zip(delta, pa, strict=True))
        pp, pv, sub = _substeps(pp, pv, a, plant.dt, plant.eta, vmax)
        return (pp, pv, a), (pp, (delta, nz, inv, sub))

    _, (Q, tape) = jax.lax.scan(body, pred, cent)
    return Q, tape


def _take_slots(p: Array, idx: Array) -> Array:
    """``p (T, B, n)`` at every agent's list slots ``idx (B, n, K)``: ``(T, B, n, K)``.

    One flat gather per control step of the horizon (cheaper on CPU than a batched one).
    """
    t, b, n = p.shape
    flat = (idx + n * jnp.arange(b, dtype=idx.dtype)[:, None, None]).reshape(-1)
    return p.reshape(t, b * n)[:, flat].reshape(t, *idx.shape)


def _with_separation(names: tuple[str, ...], separation_all: bool) -> tuple[str, ...]:
    """``names`` with "separation" after "cohesion" when ``separation_all`` asks for it."""
    if not separation_all or "separation" in names:
        return names
    at = names.index("cohesion") + 1 if "cohesion" in names else 0
    return (*names[:at], "separation", *names[at:])


@dataclass(frozen=True)
class _MPCBase:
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
            names = _with_separation(tuple(self.scenario.terms), self.separation_all)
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
        val, G = self._stage(P, ctx)
        g = rollback(G, tape, self.plant)
        lam = self.weights.lam
        effort = _dot(acc, acc)
        grad = jnp.stack([gk + 2.0 * lam * ak for gk, ak in zip(g, acc, strict=True)], axis=1)
        return val + lam * self._problem_sum(effort), grad

    def _parts(self, flock: Planar) -> list[Part]:
        """Every term's contribution: its hand gradient, else ``jax.vjp`` of its reference."""
        w = self.cost_weights
        hand = self._hand
        fallback = fallback_cmpc if flock.layout == "cmpc" else fallback_dmpc
        return [hand(t, flock, w) or fallback(t, flock, w) for t in self.terms]

    def _combine(self, flock: Planar, val: Array, G: Vec) -> tuple[Array, Vec]:
        """Sum the terms' parts: additive values, one joint penalty of the constraint terms.

        Returns the value and the gradient wrt ``P``; all pair weights are summed and
        reduced once (:meth:`_reduce_pairs`). The order of the sums is that of
        the hand-written objective before terms existed (the same float round-off): the
        penalty and its gradient enter at the last constraint term, the pair reduction
        right after, later additive gradients after that.
        """
        parts = self._parts(flock)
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

    def _hand(self, term: CostTerm, flock: Planar, w: CostWeights) -> Part | None:
        raise NotImplementedError

    def _penalty_sum(self, pen: Array) -> Array:
        raise NotImplementedError

    def _reduce_pairs(self, flock: Planar, G: Vec, pair_w: Array | None) -> Vec:
        raise NotImplementedError

    def _stage(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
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


@dataclass(frozen=True)
class CMPC(_MPCBase):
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
            return _constant_velocity(pp, pv, self.horizon, plant.eta * plant.dt), None
        # The rule chases the centroid of the agents at the start of each step.
        cent = tuple(
            jnp.concatenate(
                [jnp.mean(q, axis=-1, keepdims=True)[None], jnp.mean(p[:-1], -1, keepdims=True)]
            )
            for q, p in zip(ctx.p0, P, strict=True)
        )  # (T, B, 1)
        return pursuit(ctx.pred, cent, plant, self.predator_vmax, self.predator_amax)

    def _predator_back(self, GQ: Vec, tape: Any, n: int) -> Vec:
        """Pull ``dC/dQ`` back through the pursuit rule onto the agents: ``(T, B, 1)``."""

        def body(c: tuple, inp: tuple) -> tuple:
            gpp, gpv, carry = c
            gq, (delta, nz, inv, sub) = inp
            gpp, gpv, ga = _substeps_back(
                _add(gpp, gq), gpv, sub, self.plant.dt, self.predator_vmax
            )
            ga = _add(ga, carry)
            # a = amax delta / |delta| (Jacobian amax / |delta| (I - dhat dhat^T)), or the
            # previous acceleration when delta vanishes.
            proj = _dot(delta, ga) * inv * inv
            amax = self.predator_amax
            gdelta = tuple(
                jnp.where(nz, amax * inv * (g - proj * dk), 0.0)
                for g, dk in zip(ga, delta, strict=True)
            )
            carry = tuple(jnp.where(nz, 0.0, g) for g in ga)
            gpp = tuple(g - gd for g, gd in zip(gpp, gdelta, strict=True))
            gc = tuple(jnp.sum(gd, axis=-1, keepdims=True) / n for gd in gdelta)
            return (gpp, gpv, carry), gc

        zero = tuple(jnp.zeros_like(g[0]) for g in GQ)
        gc = jax.lax.scan(body, (zero, zero, zero), (GQ, tape), reverse=True)[1]
        # Step t's centroid is that of P[t - 1]; step 0's is the constant p0.
        return tuple(jnp.concatenate([g[1:], jnp.zeros_like(g[:1])]) for g in gc)

    def _hand(self, term: CostTerm, flock: Planar, w: CostWeights) -> Part | None:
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

    def _stage(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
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
            diff = tuple(p[..., None] - _take_slots(p, ctx.pairs) for p in c)  # (T, B, n, K)
            mask = ctx.pair_mask[None]

        def predator() -> tuple[Vec, Any]:
            Q, tape = self._predator(P, ctx)
            if tape is None:
                return Q, None
            return Q, lambda GQ: self._predator_back(GQ, tape, n)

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
        return self._combine(flock, val, G)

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


@dataclass(frozen=True)
class DMPC(_MPCBase):
    """Distributed MPC: every agent over its own sequence and its sensed neighbours.

    Costs per agent ``(B, n)``. Neighbours are chosen once per control step: the
    ``neighbors`` nearest now, and every other agent closer than ``sensing_radius``,
    in ``slots`` slots ordered nearest first (a slot beyond both holds no neighbour:
    masked, and parked :data:`~neuroflock.costs.base.FAR` away). They are predicted at
    zero acceleration (constant velocity), or with ``plan_sharing`` by their own
    previous plan shifted one control step (the usual fix in distributed MPC: agents
    broadcast their plans).

    The predator (``predator_model = "pursuit"``) is predicted by its own rule, the
    same :func:`pursuit` rollout CMPC uses, chasing the centroid each agent can
    estimate: the mean of its own constant-velocity path and its sensed neighbours'
    predicted paths. Each agent has its own predator path ``(T, B, n, P)``. Why that
    centroid: an agent senses only its neighbourhood, not the flock the predator
    chases; the estimate is exact where the neighbourhood is the flock, and elsewhere
    it lies between the agent and the true centroid, so it errs toward a predator
    heading at the agent (the safe side of dpred_min). The price, measured: agents near
    the predator give way early and the flock spreads around it and splits
    (docs/results.md, "DMPC in the predator scenario"). The agent's own part in the
    estimate is its constant-velocity path, not its plan, so the prediction stays
    independent of the decision variable (no gradient through the rule) and an agent
    cannot plan to steer the predator. ``predator_centroid = "flock"`` chases every
    agent's constant-velocity centroid instead (beyond local information: as if the
    flock shared it; it keeps the flock whole at a higher PC). ``constant_velocity``:
    the predator flies straight on (the old default; PC 70%).
    """

    neighbors: int = 5
    sensing_radius: float = 0.0
    slots: int = 0
    """Neighbour slots per agent (0: ``neighbors``); more than ``neighbors`` only with a
    sensing radius."""
    plan_sharing: bool = False
    predator_centroid: str = "sensed"
    """``sensed`` or ``flock``: the centroid the predicted predator chases (above)."""
    cohesion_nearest: bool = False
    """Cohesion over the ``neighbors`` nearest only (separation and collision over the
    whole sensed neighbourhood)."""
    name: str = "dmpc"

    def _cost_shape(self, b: int, n: int) -> tuple[int, ...]:
        return (b, n)

    def _problem_sum(self, a: Array) -> Array:
        return jnp.sum(a, axis=0)

    def neighbourhood(self, pos: Array) -> tuple[Array, Array | None]:
        """Neighbour slots ``(B, n, S)`` (indices, nearest first) and their mask.

        The mask ``(B, n, S)`` is True where the slot holds a neighbour: one of the
        ``neighbors`` nearest or closer than ``sensing_radius``; None when every slot
        does (no sensing radius).
        """
        slots = max(self.slots, self.neighbors) if self.sensing_radius > 0 else self.neighbors
        idx = knn(pos, slots)
        if slots == self.neighbors:
            return idx, None
        d2 = jnp.sum((gather(pos, idx) - pos[:, :, None]) ** 2, axis=-1)
        rank = jnp.arange(slots) < self.neighbors
        return idx, rank | (d2 < self.sensing_radius**2)

    def context(self, state: FlockState, plans: Array | None = None) -> Context:
        """:class:`Context` with the neighbours' predicted positions ``(T, B, n, S)``.

        ``plans``: every agent's previous solution shifted one control step
        ``(T, d, B, n)`` (:func:`warm_start`), used when ``plan_sharing``.
        """
        cdt = self.plant.eta * self.plant.dt
        idx, mask = self.neighbourhood(state.pos)
        if self.plan_sharing:
            if plans is None:
                plans = jnp.zeros((self.horizon, state.pos.shape[-1], *state.pos.shape[:2]))
            acc = tuple(plans[:, k] for k in range(plans.shape[1]))
            own, _ = rollout(planes(state.pos), planes(state.vel), acc, self.plant)  # (T, B, n)
            # (T, B, n) -> (T, B, n, S): each agent's neighbours' predicted positions.
            take = jax.vmap(jax.vmap(lambda q, i: q[i]), in_axes=(0, None))
            nbr = tuple(take(q, idx) for q in own)
        else:
            nbr = _constant_velocity(
                planes(gather(state.pos, idx)), planes(gather(state.vel, idx)), self.horizon, cdt
            )
        mine = _constant_velocity(planes(state.pos), planes(state.vel), self.horizon, cdt)
        if mask is not None:
            # A slot without a neighbour follows the agent's own constant-velocity path
            # FAR away, out of reach of any short-range term that ignores the mask.
            far = (FAR,) + (0.0,) * (len(nbr) - 1)
            nbr = tuple(
                jnp.where(mask[None], q, m[..., None] + f)
                for q, m, f in zip(nbr, mine, far, strict=True)
            )
        ctx = super().context(state)._replace(nbr=nbr, nbr_mask=mask)
        now = (planes(state.pos), planes(gather(state.pos, idx)))
        return ctx._replace(pred_path=self._predator_paths(ctx, now, mine))

    def sensed_centroid(self, ctx: Context, now: tuple[Vec, Vec], mine: Vec) -> Vec:
        """Each agent's estimate of the flock's centroid at the start of every control
        step, ``(T, B, n, 1)`` per component (m).

        The mean of the agent's own constant-velocity path ``mine`` ``(T, B, n)`` and its
        sensed neighbours' predicted paths ``ctx.nbr`` ``(T, B, n, S)`` (masked slots left
        out), step 0 from the positions ``now``: the agents' ``(B, n)`` and the
        neighbours' ``(B, n, S)`` per component.
        """
        own, nbrs = now
        m = 1.0 if ctx.nbr_mask is None else ctx.nbr_mask.astype(own[0].dtype)
        count = 1.0 + jnp.sum(jnp.broadcast_to(m, nbrs[0].shape), axis=-1)  # (B, n)
        out = []
        for o0, q0, o, q in zip(own, nbrs, mine, ctx.nbr, strict=True):
            o = jnp.concatenate([o0[None], o[:-1]])  # (T, B, n): start of each step
            q = jnp.concatenate([q0[None], q[:-1]])  # (T, B, n, S)
            out.append(((o + jnp.sum(m * q, axis=-1)) / count)[..., None])
        return tuple(out)

    def _predator_paths(self, ctx: Context, now: tuple[Vec, Vec], mine: Vec) -> Vec:
        """Each agent's predicted predator positions ``(T, B, n, P)`` per component."""
        pp, pv, pa = ctx.pred
        n = ctx.p0[0].shape[-1]

        def per_agent(q: Array) -> Array:  # (..., B, P) -> (..., B, n, P)
            return jnp.broadcast_to(q[..., None, :], (*q.shape[:-1], n, q.shape[-1]))

        if self.predator_model == "constant_velocity" or pp[0].shape[-1] == 0:
            cv = _constant_velocity(pp, pv, self.horizon, self.plant.eta * self.plant.dt)
            return tuple(per_agent(q) for q in cv)
        pred = tuple(tuple(per_agent(q) for q in part) for part in (pp, pv, pa))
        if self.predator_centroid == "flock":
            cent = tuple(
                jnp.broadcast_to(jnp.mean(o, axis=-1, keepdims=True)[..., None], (*o.shape, 1))
                for o in (
                    jnp.concatenate([o0[None], o[:-1]]) for o0, o in zip(now[0], mine, strict=True)
                )
            )
        else:
            cent = self.sensed_centroid(ctx, now, mine)
        return pursuit(pred, cent, self.plant, self.predator_vmax, self.predator_amax)[0]

    def _hand(self, term: CostTerm, flock: Planar, w: CostWeights) -> Part | None:
        return term.dmpc(flock, w)

    def _penalty_sum(self, pen: Array) -> Array:
        return pen

    def _reduce_pairs(self, flock: Planar, G: Vec, pair_w: Array | None) -> Vec:
        if pair_w is None:
            return G
        return tuple(g + jnp.sum(pair_w * dk, axis=-1) for g, dk in zip(G, flock.diff, strict=True))

    def _stage(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
        """Per-agent sum over the horizon of J^D ``(B, n)`` and its gradient wrt ``P``."""
        diff = tuple(p[..., None] - q for p, q in zip(P, ctx.nbr, strict=True))  # (T, B, n, N)
        flock = Planar(
            "dmpc",
            P,
            diff=diff,
            d2=_dot(diff, diff),
            mask=None if ctx.nbr_mask is None else ctx.nbr_mask[None],
            nearest=self.neighbors if self.cohesion_nearest else 0,
            centred=P,
            nbr=ctx.nbr,
            obstacles=ctx.obstacles,
            target=ctx.target,
            predator=lambda: (ctx.pred_path, None),
        )
        G = tuple(jnp.zeros_like(p) for p in P)
        stage, G = self._combine(flock, 0.0, G)
        return jnp.sum(stage, axis=0), G

    def reference_cost(self, x: Array, state: FlockState, plans: Array | None = None) -> Array:
        """The same objective from the terms' agent restrictions, ``(B, n)``: the test oracle.

        ``x``: ``(T, d, B, n)``; ``plans``: as for :meth:`context`.
        """
        w = self.cost_weights
        ctx = self.context(state, plans)
        acc = jnp.transpose(x, (0, 2, 3, 1))  # (T, B, n, d)
        ps, _ = self.plant.predict(state.pos, state.vel, acc)  # (T, B, n, d)
        nbr = jnp.stack(ctx.nbr, axis=-1)  # (T, B, n, N, d)
        q = jnp.stack(ctx.pred_path, axis=-1)  # (T, B, n, P, d)
        per_step = agent_map(
            lambda p, nb, world: agent_cost(self.terms, p, nb, world, w),
            self.neighbors if self.cohesion_nearest else 0,
        )
        stage = per_step(ps, nbr, q, state.obstacles, state.target, ctx.nbr_mask)  # (T, B, n)
        return jnp.sum(stage, axis=0) + w.lam * jnp.sum(acc * acc, axis=(0, 3))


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


def _common(m: MPCConfig, cfg: RunConfig, scenario: Scenario, problem_axes: tuple) -> dict:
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


@register_controller("cmpc")
def make_cmpc(cfg: RunConfig, scenario: Scenario) -> tuple[CMPC, tuple]:
    """CMPC from ``cfg.cmpc`` for ``scenario``."""
    ctrl = CMPC(**_common(cfg.cmpc, cfg, scenario, (2,)))
    return ctrl, ()


@register_controller("dmpc")
def make_dmpc(cfg: RunConfig, scenario: Scenario) -> tuple[DMPC, tuple]:
    """DMPC from ``cfg.dmpc`` for ``scenario``.

    ``neighbors`` and ``max_neighbors`` are clamped to n - 1 in flocks of n agents: an
    agent's neighbourhood is at most every other agent, and the objective is a sum
    over whatever neighbours it has.
    """
    m = cfg.dmpc
    n = cfg.scenario.agents
    ctrl = DMPC(
        **_common(m, cfg, scenario, (2, 3)),
        neighbors=min(m.neighbors, n - 1),
        sensing_radius=m.sensing_radius,
        slots=min(m.max_neighbors, n - 1),
        plan_sharing=m.plan_sharing,
        predator_centroid=m.predator_centroid,
        cohesion_nearest=m.cohesion_nearest,
    )
    return ctrl, ()
