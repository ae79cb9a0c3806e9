"""The safety filter around a controller: its protocol wrapper, its config and its counts."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from neuroflock.controllers.safety.barrier import CBFFilter, segment_lipschitz
from neuroflock.controllers.safety.fused import (
    filter_accelerations,
    filter_slots,
    filter_views,
    knn_once,
)
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState, bound_norm

COUNT_KEYS: tuple[str, ...] = (
    "agent_steps",
    "modified_steps",
    "delta_acc_sum",
    "braking_steps",
    "infeasible_steps",
    "uncertified_steps",
)
"""Per-flock sums the filter keeps in its carry (see :func:`safety_summary`)."""

Controller = Any
"""Any controller of the protocol (``controllers.base``, which imports this module)."""
Params = Any
Carry = Any

SAFETY_SLOTS = {2: 12, 3: 24}
"""Neighbour slots of ``safety.neighbors = 0`` by dimension: a formed 3D flock holds more
than 12 agents within an agent's reach (basic3d-set: 18% of agent-steps uncertified
with 12, none with 24; docs/safety.md)."""

SAFETY_SEP = "@"
"""``NAME@FILTER`` flies a controller behind a safety filter (``reynolds@cbf``,
``dnc:MODEL@cbf``); ``+`` stays the ensemble's."""


AT_BOUND = 0.999
"""Fraction of vmax above which a speed counts as clipped: no wind estimate that step."""
EXPLAINED = 1e-4
"""Velocity error [length / time] within which the last estimate explains a step (float32
round-off of the plant's three substeps)."""


@dataclass(frozen=True)
class SafetyFiltered:
    """``inner`` with every acceleration passed through the CBF filter ``filt``.

    Same protocol as any controller: the carry is ``(inner carry, counts)`` with the
    per-flock counts ``(B, len(COUNT_KEYS))`` summed over the control steps so far;
    with ``filt.wind > 0`` a third entry ``(estimate, velocity then, command then,
    started)`` (``(B, n, d)`` three times and a bool scalar): each agent's measured
    disturbance (:meth:`estimate`). With ``filt.agent_sensing`` the filter reads the
    local views of the :class:`~neuroflock.controllers.perturb.Perturbed` inside it.
    """

    inner: Controller
    filt: CBFFilter

    @property
    def name(self) -> str:
        return f"{self.inner.name}+cbf"

    def init(self, params: Params, state: FlockState) -> Carry:
        counts = jnp.zeros((state.batch, len(COUNT_KEYS)), jnp.float32)
        if self.filt.wind > 0:
            zero = jnp.zeros_like(state.pos)
            measured = (zero, state.vel, zero, jnp.zeros((), bool))
            return (self.inner.init(params, state), counts, measured)
        return (self.inner.init(params, state), counts)

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]:
        inner_carry, counts = carry[0], carry[1]
        wind = None
        if self.filt.wind > 0:
            est, v_then, u_then, started = carry[2]
            wind = jnp.where(started, self.estimate(est, v_then, state.vel, u_then), est)
        views = None
        if self.filt.agent_sensing and hasattr(self.inner, "observation"):
            views = self.inner.observation(params, state, inner_carry)[0]
        # A controller that reads kNN slots (a DNC: `knn_slots`) takes the filter's:
        # one kNN of the larger count serves both, since the first N slots of a kNN
        # of K >= N are the kNN of N (nearest first, ties by index: spatial/neighbors).
        own = getattr(self.inner, "knn_slots", 0)
        if own:
            idx = knn_once(state.pos, max(own, filter_slots(self.filt, state.agents)))
            acc, inner_carry = self.inner.step(params, state, inner_carry, idx=idx)
        else:
            idx = None
            acc, inner_carry = self.inner.step(params, state, inner_carry)
        if views is None:
            safe, step_counts = filter_accelerations(self.filt, state, acc, idx, wind)
        else:
            safe, step_counts = self._on_views(state, views, acc, wind)
        if wind is None:
            return safe, (inner_carry, counts + step_counts)
        measured = (wind, state.vel, safe, jnp.ones((), bool))
        return safe, (inner_carry, counts + step_counts, measured)

    def estimate(self, est: Array, v_then: Array, v_now: Array, u_then: Array) -> Array:
        """Each agent's disturbance ``(B, n, d)`` measured over the last control step:
        ``(v_now - v_then) / (eta dt) - u_then``, exact while the speed stays below
        vmax (semi-implicit Euler with a held acceleration), bounded by ``filt.wind``;
        ``est`` kept where the speed was at the bound."""
        f = self.filt
        # The estimate explains the step (the plant's clipped substeps under the command
        # plus the estimate land where the agent is): keep it, also through a turn at
        # vmax that the formula below would misread.
        v = v_then
        for _ in range(f.eta):
            v = bound_norm(v + f.dt * (u_then + est), f.vmax)
        explained = jnp.linalg.norm(v - v_now, axis=-1, keepdims=True) <= EXPLAINED
        residual = bound_norm((v_now - v_then) / f.hold - u_then, f.wind)
        top = f.vmax * AT_BOUND
        free = (jnp.linalg.norm(v_now, axis=-1, keepdims=True) < top) & (
            jnp.linalg.norm(v_then, axis=-1, keepdims=True) < top
        )
        return jnp.where(free & ~explained, residual, est)

    def _on_views(
        self, state: FlockState, views: FlockState, acc: Array, wind: Array | None
    ) -> tuple[Array, Array]:
        """The filter on every agent's own view (its row 0 set to its true state: its
        own inertial sensing); the per-flock counts as :func:`filter_accelerations`'s."""
        b, n, d = state.pos.shape
        if views.batch == b:  # one observation shared by every agent (a broadcast)
            views = _shared_views(views)
        own_p, own_v = state.pos.reshape(b * n, d), state.vel.reshape(b * n, d)
        views = views.replace(
            pos=views.pos.at[:, 0].set(own_p.astype(views.pos.dtype)),
            vel=views.vel.at[:, 0].set(own_v.astype(views.vel.dtype)),
        )
        w = None if wind is None else wind.reshape(b * n, d)
        nominal = jnp.where(jnp.isfinite(acc), acc, 0.0).reshape(b * n, d)
        safe, flags = filter_views(self.filt, views, nominal, w)
        per_flock = jnp.concatenate(
            [jnp.full((b, 1), n, jnp.float32), flags.reshape(b, n, -1).sum(axis=1)], axis=1
        )
        return safe.reshape(b, n, d), per_flock


def _shared_views(obs: FlockState) -> FlockState:
    """``B * n`` views of one observation ``(B, n, ...)`` shared by its agents: agent
    i's view has i in row 0 (rows 0 and i swapped) so that each can be filtered as the
    observer of a local view."""
    n = obs.agents
    perm = np.tile(np.arange(n), (n, 1))
    perm[np.arange(n), 0] = np.arange(n)
    perm[np.arange(n), np.arange(n)] = 0

    def each(x: Array) -> Array:  # every agent's view of a per-flock array
        return jnp.repeat(x, n, axis=0)

    return FlockState(
        pos=obs.pos[:, perm].reshape(obs.batch * n, n, -1),
        vel=obs.vel[:, perm].reshape(obs.batch * n, n, -1),
        pred_pos=each(obs.pred_pos),
        pred_vel=each(obs.pred_vel),
        pred_acc=each(obs.pred_acc),
        obstacles=each(obs.obstacles),
        target=each(obs.target),
    )


def make_filter(cfg: Any, scenario: Any) -> CBFFilter:
    """The :class:`CBFFilter` of a run config's ``safety`` section for ``scenario``."""
    s, p, sc = cfg.safety, cfg.plant, cfg.scenario
    filt = CBFFilter(
        dim=scenario.dim,
        dt=float(p.dt),
        eta=int(p.eta),
        vmax=float(p.vmax),
        amax=float(p.amax),
        dmin=float(sc.dmin),
        dpred_min=float(sc.dpred_min),
        margin=float(s.margin),
        gamma=float(s.gamma),
        neighbors=int(s.neighbors) or SAFETY_SLOTS[scenario.dim],
        iterations=int(s.iterations),
        obstacles=any(el.field == "obstacles" for el in scenario.elements),
        predator=bool(scenario.has_predator),
        pred_vmax=float(sc.predator_factor * p.vmax),
        pred_amax=float(sc.predator_factor * p.amax),
        pred_headway=float(s.predator_headway),
        pred_gamma=float(s.predator_gamma),
        wind=float(s.wind_bound * p.amax),
    )
    if s.sensing == "exact":
        return filt
    return dataclasses.replace(filt, **_sensing_bounds(cfg, filt))


def _sensing_bounds(cfg: Any, filt: CBFFilter) -> dict[str, Any]:
    """The error bounds of the agent-sensing filter (docs/safety.md, "On the agent's own
    sensing"): a neighbour sensed ``k = delay`` control steps ago with noise at most
    ``noise_bound`` SDs, moved on by its sensed velocity (``predict``
    ``constant_velocity``) or not at all (``none``), under an acceleration of at most
    ``amax + wind``; ``filt``: the filter they are added to (its braking law sets the
    segment's Lipschitz constant)."""
    s, q, p = cfg.safety, cfg.perturb, cfg.plant
    if q.delay and q.predict not in ("none", "constant_velocity"):
        raise ConfigError(
            "safety.sensing = 'agent' bounds the error of perturb.predict = 'none' or "
            f"'constant_velocity', got {q.predict!r}"
        )
    ep, ev = s.noise_bound * q.pos_noise, s.noise_bound * q.vel_noise
    age = q.delay * p.eta * p.dt  # time units
    acc = p.amax * (1.0 + s.wind_bound)
    if cfg.controller in ("cmpc", "dmpc"):
        # A broadcast is rolled forward by the commands the controller issued, not the
        # ones the filter applied: what is left is at most their difference and the wind.
        acc = p.amax * (2.0 + s.wind_bound)
    if q.delay and q.predict == "constant_velocity":
        m = q.delay * p.eta  # plant steps since the neighbour was sensed
        e_pos = ep + age * ev + p.dt**2 * acc * m * (m + 1) / 2.0
        e_vel = ev + age * acc
    else:
        e_pos = ep + age * p.vmax
        e_vel = ev + min(age * acc, 2.0 * p.vmax)
    return {
        "sense_pos": float(e_pos),
        "sense_seg": float(e_pos + segment_lipschitz(filt) * e_vel),
        "sense_obs": float(ep if q.hazards else 0.0),
        "agent_sensing": True,
    }


def wrap(controller: Controller, cfg: Any, scenario: Any) -> Controller:
    """``controller`` behind the filter when ``cfg.safety.filter`` asks for one."""
    if cfg.safety.filter == "none":
        return controller
    return SafetyFiltered(controller, make_filter(cfg, scenario))


def safety_summary(counts: Any) -> dict[str, float]:
    """``metrics.json`` entries from the summed counts ``(B, len(COUNT_KEYS))``.

    ``modified_steps``: agent-control-steps whose acceleration the filter changed;
    ``mean_delta_acc``: mean ``|a - a_nom|`` over all agent-steps (acceleration units);
    ``braking_steps``: agent-steps that fell back to braking; ``infeasible_steps``:
    agent-steps where no candidate met every constraint (the hard ones still hold);
    ``uncertified_steps``: agent-steps with more agents in range than slots.
    """
    tot = np.asarray(counts, dtype=np.float64).sum(axis=0)
    c = dict(zip(COUNT_KEYS, tot, strict=True))
    steps = max(c["agent_steps"], 1.0)
    return {
        "safety_agent_steps": int(c["agent_steps"]),
        "modified_steps": int(c["modified_steps"]),
        "modified_fraction": float(c["modified_steps"] / steps),
        "mean_delta_acc": float(c["delta_acc_sum"] / steps),
        "braking_steps": int(c["braking_steps"]),
        "infeasible_steps": int(c["infeasible_steps"]),
        "uncertified_steps": int(c["uncertified_steps"]),
    }
