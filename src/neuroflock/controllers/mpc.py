"""Centralized and distributed MPC (paper Sec. II-A, Eq. 5-8; SPEC section 3).

**CMPC** optimises all agents' acceleration sequences ``(T, n, d)`` of each flock
jointly against the flock-wide objective (J1-J4, chosen by the scenario), predicting
the agents with the plant's own model and the predator with its known pursuit rule
(or constant velocity). **DMPC** gives every agent its own problem over its own
sequence ``(T, d)`` and its N nearest neighbours, predicted at zero acceleration
(constant velocity); all agents' problems of all flocks are solved at once.

Both use :func:`neuroflock.controllers.solver.solve` (projected gradient descent onto
the amax ball with exact gradients from ``jax.vjp``) warm-started from the previous
solution shifted by one control step (the last step repeated).

Open choices and why (the paper leaves them open; SPEC sections 3, 7, 8):

- horizon T = 6 control steps: the authors' value.
- lambda = 1: the authors' effective weight (their cost divides both terms by T).
- omega_t = 10: the authors' target weight.
- separation: the smooth cutoff ``max(1/d^2 - 1/r^2, 0)`` (a hard cutoff makes the
  optimiser park pairs at r); r is calibrated so that CMPC reproduces the paper's
  Table I diameter (see ``benchmarks/calibrate.py``).
- penalty form: ``smooth`` (squared violation) by default; the paper's exact 2-norm
  penalty chatters under gradient descent. Both are reported side by side.
- DMPC predicts the predator at constant velocity: an agent knows only its
  neighbourhood, not the flock centroid that the predator pursues.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from neuroflock.config import MPCConfig, RunConfig
from neuroflock.controllers.base import register_controller
from neuroflock.controllers.solver import SolverSettings, solve
from neuroflock.costs.objectives import CostWeights, agent_horizon_cost, horizon_cost
from neuroflock.neighbors import gather, knn
from neuroflock.plants import make_plant
from neuroflock.plants.point_mass import PointMass, point_mass_substeps
from neuroflock.scenarios import Scenario
from neuroflock.scenarios.obstacles import signed_distance_and_closest
from neuroflock.scenarios.predator import pursuit_acceleration
from neuroflock.state import Array, FlockState


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MPCCarry:
    """Carried between control steps: the last solution and solver diagnostics.

    ``x``: the acceleration sequences (CMPC ``(B, T, n, d)``; DMPC ``(B, n, T, d)``);
    ``cost``: final objective per problem (CMPC ``(B,)``; DMPC ``(B, n)``);
    ``iterations``: iterations the solver ran in the last control step.
    """

    x: Array
    cost: Array
    iterations: Array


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


def _shift(x: Array, axis: int) -> Array:
    """Warm start: drop the applied first step, repeat the last one."""
    rest = jax.lax.slice_in_dim(x, 1, None, axis=axis)
    last = jax.lax.slice_in_dim(x, -1, None, axis=axis)
    return jnp.concatenate([rest, last], axis=axis)


@dataclass(frozen=True)
class CMPC:
    """Centralized MPC over each whole flock (hashable static config)."""

    plant: PointMass
    scenario: Scenario
    weights: CostWeights
    horizon: int
    solver: SolverSettings
    warm_start: bool
    predator_model: str
    predator_vmax: float
    predator_amax: float
    name: str = "cmpc"

    def init(self, params: Any, state: FlockState) -> MPCCarry:
        b, n, d = state.pos.shape
        return MPCCarry(
            jnp.zeros((b, self.horizon, n, d), state.pos.dtype),
            jnp.zeros((b,), state.pos.dtype),
            jnp.array(0),
        )

    def _predator(self, pos0: Array, ps: Array, pp: Array, pv: Array, pa: Array) -> Array:
        """Predicted predator positions ``(T, P, d)`` of one flock."""
        plant = self.plant
        if self.predator_model == "constant_velocity":
            steps = jnp.arange(1, self.horizon + 1, dtype=pp.dtype)[:, None, None]
            return pp + steps * plant.eta * plant.dt * pv
        starts = jnp.concatenate([pos0[None], ps[:-1]])  # agents at the start of each step

        def one(c, agents):
            p, v, a = c
            a = pursuit_acceleration(agents, p, a, self.predator_amax)
            p, v, _, _ = point_mass_substeps(
                p,
                v,
                a,
                dt=plant.dt,
                eta=plant.eta,
                vmax=self.predator_vmax,
                amax=self.predator_amax,
            )
            return (p, v, a), p

        _, traj = jax.lax.scan(one, (pp, pv, pa), starts)
        return traj

    def flock_cost(self, x: Array, state: FlockState) -> Array:
        """Objective of each flock's sequence ``x (B, T, n, d)`` -> ``(B,)``."""
        sc = self.scenario

        def one(xb, pos, vel, pp, pv, pa, obstacles, target):
            ps, _ = self.plant.predict(pos, vel, xb)  # (T, n, d)
            kw = {}
            if sc.has_obstacles:
                kw["obs_dist"] = signed_distance_and_closest(ps, obstacles[None])[0]
            if sc.has_predator:
                kw["pred_pos"] = self._predator(pos, ps, pp, pv, pa)
            if sc.has_target:
                kw["target"] = target
            return horizon_cost(sc.objective, ps, xb, self.weights, **kw)

        s = state
        return jax.vmap(one)(
            x, s.pos, s.vel, s.pred_pos, s.pred_vel, s.pred_acc, s.obstacles, s.target
        )

    def step(self, params: Any, state: FlockState, carry: MPCCarry) -> tuple[Array, MPCCarry]:
        x0 = _shift(carry.x, 1) if self.warm_start else jnp.zeros_like(carry.x)
        x, f, it = solve(lambda x: self.flock_cost(x, state), x0, self.solver)
        return x[:, 0], MPCCarry(x, f, it)


@dataclass(frozen=True)
class DMPC:
    """Distributed MPC: every agent over its own sequence and N nearest neighbours."""

    plant: PointMass
    scenario: Scenario
    weights: CostWeights
    horizon: int
    neighbors: int
    solver: SolverSettings
    warm_start: bool
    name: str = "dmpc"

    def init(self, params: Any, state: FlockState) -> MPCCarry:
        b, n, d = state.pos.shape
        return MPCCarry(
            jnp.zeros((b, n, self.horizon, d), state.pos.dtype),
            jnp.zeros((b, n), state.pos.dtype),
            jnp.array(0),
        )

    def agent_costs(self, x: Array, state: FlockState) -> Array:
        """Every agent's objective for its own sequence ``x (B, n, T, d)`` -> ``(B, n)``."""
        sc, plant = self.scenario, self.plant
        cdt = plant.eta * plant.dt
        idx = knn(state.pos, self.neighbors)
        steps = jnp.arange(1, self.horizon + 1, dtype=state.pos.dtype)
        # Neighbours at zero acceleration: constant velocity, (B, n, T, N, d).
        npos = gather(state.pos, idx)[:, :, None] + (
            steps[None, None, :, None, None] * cdt * gather(state.vel, idx)[:, :, None]
        )
        ps, _ = plant.predict(state.pos, state.vel, jnp.moveaxis(x, 2, 0))  # (T, B, n, d)
        own = jnp.moveaxis(ps, 0, 2)  # (B, n, T, d)
        kw = {}
        if sc.has_obstacles:
            kw["obs_dist_i"] = signed_distance_and_closest(own, state.obstacles[:, None])[0]
        if sc.has_predator:
            pred = (
                state.pred_pos[:, None] + steps[None, :, None, None] * cdt * state.pred_vel[:, None]
            )  # (B, T, P, d)
            kw["pred_pos"] = jnp.broadcast_to(pred[:, None], (*own.shape[:2], *pred.shape[1:]))
        if sc.has_target:
            kw["target"] = jnp.broadcast_to(state.target[:, None], own.shape[:2] + own.shape[-1:])
        return agent_horizon_cost(sc.objective, own, npos, x, self.weights, **kw)

    def step(self, params: Any, state: FlockState, carry: MPCCarry) -> tuple[Array, MPCCarry]:
        x0 = _shift(carry.x, 2) if self.warm_start else jnp.zeros_like(carry.x)
        x, f, it = solve(lambda x: self.agent_costs(x, state), x0, self.solver)
        return x[:, :, 0], MPCCarry(x, f, it)


def _settings(m: MPCConfig, amax: float, batch_ndim: int) -> SolverSettings:
    return SolverSettings(
        rule=m.rule,
        iterations=m.iterations,
        step=m.step,
        tol=m.tol,
        amax=amax,
        batch_ndim=batch_ndim,
    )


@register_controller("cmpc")
def make_cmpc(cfg: RunConfig, scenario: Scenario) -> tuple[CMPC, tuple]:
    """CMPC from ``cfg.cmpc`` for ``scenario``."""
    m = cfg.cmpc
    plant = make_plant(cfg.plant, scenario.dim)
    f = cfg.scenario.predator_factor
    ctrl = CMPC(
        plant=plant,
        scenario=scenario,
        weights=cost_weights(m, cfg),
        horizon=m.horizon,
        solver=_settings(m, plant.amax, 1),
        warm_start=m.warm_start,
        predator_model=m.predator_model,
        predator_vmax=f * plant.vmax,
        predator_amax=f * plant.amax,
    )
    return ctrl, ()


@register_controller("dmpc")
def make_dmpc(cfg: RunConfig, scenario: Scenario) -> tuple[DMPC, tuple]:
    """DMPC from ``cfg.dmpc`` for ``scenario``."""
    m = cfg.dmpc
    plant = make_plant(cfg.plant, scenario.dim)
    ctrl = DMPC(
        plant=plant,
        scenario=scenario,
        weights=cost_weights(m, cfg),
        horizon=m.horizon,
        neighbors=min(m.neighbors, cfg.scenario.agents - 1),
        solver=_settings(m, plant.amax, 2),
        warm_start=m.warm_start,
    )
    return ctrl, ()
