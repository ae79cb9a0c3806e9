"""The closed-loop runner: B flocks, any controller, any plant, every time step kept.

One control step: the controller maps (state, carry) to accelerations ``(B, n, d)``,
the runner bounds them by amax, the predator (if any) picks its pursuit
acceleration, and both are held for eta time steps of their plants. The loop is a
``lax.scan`` inside ``jax.jit``; long runs are cut into chunks of control steps so a
progress bar can advance between them (the chunk function compiles once).

Each control step also reports, per flock, whether its accelerations and states
stayed finite; after each chunk the runner looks for the first control step that
did not, and stops there (see :func:`run_closed_loop`), so a diverging run keeps
its finite part instead of filling the rest with NaN.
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
        return (s, cc), (*out, _all_finite_per_flock(out))

    (state, carry), outs = jax.lax.scan(body, (state, carry), None, length=steps)
    return state, carry, outs


def _all_finite_per_flock(out: tuple) -> Array:
    """``(B,)`` bool: whether one control step's outputs are all finite, per flock.

    ``out`` is :func:`world_step`'s ``(pos, vel, acc, pred_pos, pred_vel)``, batch on
    axis 1 of the per-time-step sequences and axis 0 of ``acc``. A few reductions
    per control step: negligible beside the controller.
    """
    ps, vs, acc, pps, pvs = out
    per_flock = [
        jnp.isfinite(a).all(axis=tuple(i for i in range(a.ndim) if i != 1))
        for a in (ps, vs, pps, pvs)
    ]
    per_flock.append(jnp.isfinite(acc).all(axis=tuple(range(1, acc.ndim))))
    return jnp.stack(per_flock).all(axis=0)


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
    return_carry: bool = False,
) -> Trajectory | tuple[Trajectory, Carry]:
    """Simulate ``steps`` control steps of every flock in ``state``.

    Args:
      controller, params: a controller of the protocol and its parameters.
      state: initial :class:`FlockState` with batch B.
      dyn: the run's static dynamics.
      steps: number of control steps K.
      chunk: control steps per jitted call (progress granularity).
      progress: called with the number of control steps just completed.
      return_carry: also return the controller's carry after the last chunk run (a
        safety filter keeps its counts there; for a stopped run that chunk includes
        the control steps from the non-finite one to its end).
    Returns:
      The :class:`Trajectory` at every time step. A run whose state goes non-finite
      (NaN or inf: a diverging controller, an overflowing plant) stops there: the
      trajectory keeps the control steps before the first bad one, k, and carries
      ``nonfinite = {"step": k, "flocks": [...]}`` (the flocks bad at step k). k can
      be 0: then the trajectory holds the initial state only (which is where the
      problem lies if that state was not finite to begin with).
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
    nonfinite = None
    while done < steps:
        n = min(chunk, steps - done)
        state, carry, outs = _run_chunk(controller, dyn, n, params, state, carry)
        # The outputs come to the host anyway; the finite flags (n, B) ride along.
        *outs, ok = jax.device_get(outs)
        bad_steps = np.flatnonzero(~ok.all(axis=1))
        if bad_steps.size:
            j = int(bad_steps[0])
            nonfinite = {"step": done + j, "flocks": np.flatnonzero(~ok[j]).tolist()}
            pieces.append([o[:j] for o in outs])
            if progress is not None and j:
                progress(j)
            break
        pieces.append(outs)
        done += n
        if progress is not None:
            progress(n)
    ps, vs, acc, pps, pvs = (np.concatenate([p[i] for p in pieces]) for i in range(5))

    def every_step(seq: np.ndarray, first: Array) -> np.ndarray:
        # seq: (K, eta, B, m, d) -> (B, K*eta + 1, m, d) with the initial state first
        k, e, b = seq.shape[:3]
        flat = np.moveaxis(seq.reshape(k * e, b, *seq.shape[3:]), 0, 1)
        return np.concatenate([np.asarray(first)[:, None], flat], axis=1)

    traj = Trajectory(
        pos=every_step(ps, init.pos),
        vel=every_step(vs, init.vel),
        acc=np.moveaxis(acc, 0, 1),
        pred_pos=every_step(pps, init.pred_pos),
        pred_vel=every_step(pvs, init.pred_vel),
        obstacles=np.asarray(init.obstacles),
        target=np.asarray(init.target),
        dt=dyn.plant.dt,
        eta=dyn.plant.eta,
        nonfinite=nonfinite,
    )
    return (traj, carry) if return_carry else traj


def make_dynamics(plant: Any, scenario: Scenario, predator_factor: float) -> Dynamics:
    """The run's :class:`Dynamics` for ``plant`` in ``scenario``."""
    return Dynamics(
        plant=plant,
        predator_vmax=float(predator_factor * plant.vmax),
        predator_amax=float(predator_factor * plant.amax),
        has_predator=scenario.has_predator,
    )
