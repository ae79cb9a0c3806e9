"""The closed-loop runner: B flocks, any controller, any plant, every time step kept.

One control step: the controller maps (state, carry) to accelerations ``(B, n, d)``,
the runner bounds them by amax, the predator (if any) picks its pursuit
acceleration, and both are held for eta time steps of their plants. The loop is a
``lax.scan`` inside ``jax.jit``; long runs are cut into chunks of control steps so a
progress bar can advance between them (the chunk function compiles once).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.controllers.base import Carry, Controller, Params
from neuroflock.core.state import Array, FlockState, bound_norm
from neuroflock.core.trajectory import Trajectory
from neuroflock.plants.point_mass import point_mass_substeps
from neuroflock.scenarios import Scenario
from neuroflock.scenarios.predator import pursuit_acceleration


@dataclass(frozen=True)
class Dynamics:
    """Static world dynamics of a run: the agents' plant and the predator's limits."""

    plant: Any
    predator_vmax: float
    predator_amax: float
    has_predator: bool


def world_step(dyn: Dynamics, state: FlockState, acc: Array) -> tuple[FlockState, tuple]:
    """Advance the agents by one control step under ``acc`` and the predator by its rule.

    Returns the new state and the per-time-step ``(pos, vel, pred_pos, pred_vel)``
    sequences, each ``(eta, B, ., d)``.
    """
    acc = bound_norm(acc, dyn.plant.amax)
    new, ps, vs = dyn.plant.advance(state, acc)
    if dyn.has_predator:
        pacc = pursuit_acceleration(state.pos, state.pred_pos, state.pred_acc, dyn.predator_amax)
        pp, pv, pps, pvs = point_mass_substeps(
            state.pred_pos,
            state.pred_vel,
            pacc,
            dt=dyn.plant.dt,
            eta=dyn.plant.eta,
            vmax=dyn.predator_vmax,
            amax=dyn.predator_amax,
        )
        new = new.replace(pred_pos=pp, pred_vel=pv, pred_acc=pacc)
    else:
        pps = jnp.broadcast_to(state.pred_pos, (dyn.plant.eta, *state.pred_pos.shape))
        pvs = jnp.broadcast_to(state.pred_vel, (dyn.plant.eta, *state.pred_vel.shape))
    return new, (ps, vs, acc, pps, pvs)


@partial(jax.jit, static_argnames=("controller", "dyn", "steps"))
def _run_chunk(
    controller: Controller,
    dyn: Dynamics,
    steps: int,
    params: Params,
    state: FlockState,
    carry: Carry,
) -> tuple[FlockState, Carry, tuple]:
    def body(c, _):
        s, cc = c
        acc, cc = controller.step(params, s, cc)
        s, out = world_step(dyn, s, acc)
        return (s, cc), out

    (state, carry), outs = jax.lax.scan(body, (state, carry), None, length=steps)
    return state, carry, outs


@partial(jax.jit, static_argnames=("controller",))
def _init_carry(controller: Controller, params: Params, state: FlockState) -> Carry:
    return controller.init(params, state)


def run_closed_loop(
    controller: Controller,
    params: Params,
    state: FlockState,
    dyn: Dynamics,
    steps: int,
    *,
    chunk: int = 64,
    progress: Callable[[int], None] | None = None,
) -> Trajectory:
    """Simulate ``steps`` control steps of every flock in ``state``.

    Args:
      controller, params: a controller of the protocol and its parameters.
      state: initial :class:`FlockState` with batch B.
      dyn: the run's static dynamics.
      steps: number of control steps K.
      chunk: control steps per jitted call (progress granularity).
      progress: called with the number of control steps just completed.
    Returns:
      The :class:`Trajectory` at every time step.
    """
    if steps < 1:
        raise ValueError(f"need at least one control step, got {steps}")
    if isinstance(state.plant, tuple) and not state.plant:
        # Richer plants (the quadrotor) keep attitude etc. in state.plant.
        state = state.replace(plant=dyn.plant.init(state.pos, state.vel))
    carry = _init_carry(controller, params, state)
    init = state
    pieces = []
    done = 0
    while done < steps:
        n = min(chunk, steps - done)
        state, carry, outs = _run_chunk(controller, dyn, n, params, state, carry)
        pieces.append(jax.device_get(outs))
        done += n
        if progress is not None:
            progress(n)
    ps, vs, acc, pps, pvs = (np.concatenate([p[i] for p in pieces]) for i in range(5))

    def every_step(seq: np.ndarray, first: Array) -> np.ndarray:
        # seq: (K, eta, B, m, d) -> (B, K*eta + 1, m, d) with the initial state first
        k, e, b = seq.shape[:3]
        flat = np.moveaxis(seq.reshape(k * e, b, *seq.shape[3:]), 0, 1)
        return np.concatenate([np.asarray(first)[:, None], flat], axis=1)

    return Trajectory(
        pos=every_step(ps, init.pos),
        vel=every_step(vs, init.vel),
        acc=np.moveaxis(acc, 0, 1),
        pred_pos=every_step(pps, init.pred_pos),
        pred_vel=every_step(pvs, init.pred_vel),
        obstacles=np.asarray(init.obstacles),
        target=np.asarray(init.target),
        dt=dyn.plant.dt,
        eta=dyn.plant.eta,
    )


def make_dynamics(plant: Any, scenario: Scenario, predator_factor: float) -> Dynamics:
    """The run's :class:`Dynamics` for ``plant`` in ``scenario``."""
    return Dynamics(
        plant=plant,
        predator_vmax=float(predator_factor * plant.vmax),
        predator_amax=float(predator_factor * plant.amax),
        has_predator=scenario.has_predator,
    )
