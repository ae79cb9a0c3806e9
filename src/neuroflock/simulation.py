"""The closed-loop runner: B flocks, any controller, any plant, every time step kept.

One control step: the controller maps (state, carry) to accelerations ``(B, n, d)``,
the runner bounds them by amax, the predator (if any) picks its pursuit
acceleration, and both are held for eta time steps of their plants. The loop is a
``lax.scan`` inside ``jax.jit``; long runs are cut into chunks of control steps so a
progress bar can advance between them. Every chunk, the last (partial) one included, is
the same scan of ``chunk`` steps with a traced count of live steps (the others skip
through ``lax.cond``), so a run compiles its loop once whatever its length: a run of
334 control steps in chunks of 64 used to compile a second, 14-step loop, which at
10,000 agents cost more than the run's steps.

The runner keeps every time step by default (the paper's record); ``keep`` thins it on
the host chunk by chunk, never below the control steps, which the metrics read.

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


def world_step(
    dyn: Dynamics, state: FlockState, acc: Array, extra: Array | None = None
) -> tuple[FlockState, tuple]:
    """Advance the agents by one control step under ``acc`` and the predator by its rule.

    ``extra`` ``(B, n, d)``: an acceleration the world adds to the bounded command
    (actuation noise, wind: :class:`~neuroflock.controllers.perturb.Disturbed`); the
    applied (and recorded) acceleration is their sum. Returns the new state and the
    per-time-step ``(pos, vel, acc, pred_pos, pred_vel)`` sequences (acc once per
    control step), each ``(eta, B, ., d)``.
    """
    acc = bound_norm(acc, dyn.plant.amax)
    if extra is None:
        new, ps, vs = dyn.plant.advance(state, acc)
    else:
        new, ps, vs = dyn.plant.advance(state, acc, extra=extra)
        acc = acc + extra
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
    active: Array | None = None,
) -> tuple[FlockState, Carry, tuple]:
    """``steps`` control steps in one scan; with ``active`` (a traced int), only the
    first ``active`` are flown and the rest return zeros (finite flag False) and leave
    the state and carry as they are."""

    def live(c):
        s, cc = c
        acc, cc = controller.step(params, s, cc)
        extra = controller.disturbance(cc) if hasattr(controller, "disturbance") else None
        s, out = world_step(dyn, s, acc, extra)
        return (s, cc), (*out, _all_finite_per_flock(out))

    if active is None:
        (state, carry), outs = jax.lax.scan(lambda c, _: live(c), (state, carry), None, steps)
        return state, carry, outs
    out_shapes = jax.eval_shape(live, (state, carry))[1]

    def idle(c):
        return c, jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), out_shapes)

    def body(c, i):
        return jax.lax.cond(i < active, live, idle, c)

    (state, carry), outs = jax.lax.scan(body, (state, carry), jnp.arange(steps))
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


def kept_time_steps(control_steps: int, eta: int, keep: int) -> np.ndarray:
    """The time steps a run of ``control_steps`` keeps: ``0..K*eta`` that are multiples
    of ``keep`` or of ``eta`` (every control step, for the metrics), and the last."""
    t = np.arange(control_steps * eta + 1)
    mask = (t % keep == 0) | (t % eta == 0)
    mask[-1] = True
    return t[mask]


def run_closed_loop(
    controller: Controller,
    params: Params,
    state: FlockState,
    dyn: Dynamics,
    steps: int,
    *,
    chunk: int = 64,
    progress: Callable[[int], None] | None = None,
    keep: int = 1,
    on_states: Callable[[int, np.ndarray], None] | None = None,
    return_carry: bool = False,
) -> Trajectory | tuple[Trajectory, Carry]:
    """Simulate ``steps`` control steps of every flock in ``state``.

    Args:
      controller, params: a controller of the protocol and its parameters.
      state: initial :class:`FlockState` with batch B.
      dyn: the run's static dynamics.
      steps: number of control steps K.
      chunk: control steps per jitted call (progress granularity); one loop of this
        length is compiled and serves every chunk, the last partial one included.
      progress: called with the number of control steps just completed.
      keep: keep the time steps that are multiples of ``keep`` or of eta (so every
        control step, which the metrics need); 1 keeps every time step. Thinned chunk
        by chunk on the host: the run never holds more than that.
      on_states: called with ``(k, pos)`` for the agents' positions ``(B, m, n, d)``
        at control states ``k..k+m-1`` as they arrive (the initial state first, then
        each chunk), e.g. to count pairs beside the loop
        (:class:`~neuroflock.spatial.metrics.PairwiseStream`).
      return_carry: also return the controller's carry after the last chunk run (a
        safety filter keeps its counts there; for a stopped run that chunk includes
        the control steps from the non-finite one to its end).
    Returns:
      The :class:`Trajectory` at every time step (or those ``keep`` keeps, listed in
      its ``time_steps``). A run whose state goes non-finite
      (NaN or inf: a diverging controller, an overflowing plant) stops there: the
      trajectory keeps the control steps before the first bad one, k, and carries
      ``nonfinite = {"step": k, "flocks": [...]}`` (the flocks bad at step k). k can
      be 0: then the trajectory holds the initial state only (which is where the
      problem lies if that state was not finite to begin with).
    """
    if steps < 1:
        raise ValueError(f"need at least one control step, got {steps}")
    if keep < 1:
        raise ValueError(f"keep must be at least 1, got {keep}")
    if isinstance(state.plant, tuple) and not state.plant:
        # Richer plants (the quadrotor) keep attitude etc. in state.plant.
        state = state.replace(plant=dyn.plant.init(state.pos, state.vel))
    carry = _init_carry(controller, params, state)
    init = state
    eta = dyn.plant.eta
    if on_states is not None:
        on_states(0, np.asarray(init.pos)[:, None])
    length = max(1, chunk)
    pieces = []
    done = 0
    nonfinite = None
    while done < steps:
        n = min(length, steps - done)
        state, carry, outs = _run_chunk(
            controller, dyn, length, params, state, carry, jnp.asarray(n, jnp.int32)
        )
        # The outputs come to the host anyway; the finite flags (n, B) ride along.
        *outs, ok = (o[:n] for o in jax.device_get(outs))
        bad_steps = np.flatnonzero(~ok.all(axis=1))
        good = int(bad_steps[0]) if bad_steps.size else n
        if on_states is not None and good:
            on_states(done + 1, np.swapaxes(outs[0][:good, -1], 0, 1))
        if bad_steps.size:
            j = good
            nonfinite = {"step": done + j, "flocks": np.flatnonzero(~ok[j]).tolist()}
            pieces.append(_thin([o[:j] for o in outs], done, eta, keep))
            if progress is not None and j:
                progress(j)
            break
        pieces.append(_thin(outs, done, eta, keep))
        done += n
        if progress is not None:
            progress(n)
    ps, vs, acc, pps, pvs = (np.concatenate([p[i] for p in pieces]) for i in range(5))
    kept = done if nonfinite is None else nonfinite["step"]

    def with_first(seq: np.ndarray, first: Array) -> np.ndarray:
        # seq: (T, B, m, d) -> (B, T+1, m, d) with the initial state first
        return np.concatenate([np.asarray(first)[:, None], np.moveaxis(seq, 0, 1)], axis=1)

    traj = Trajectory(
        pos=with_first(ps, init.pos),
        vel=with_first(vs, init.vel),
        acc=np.moveaxis(acc, 0, 1),
        pred_pos=with_first(pps, init.pred_pos),
        pred_vel=with_first(pvs, init.pred_vel),
        obstacles=np.asarray(init.obstacles),
        target=np.asarray(init.target),
        dt=dyn.plant.dt,
        eta=eta,
        nonfinite=nonfinite,
        time_steps=None if keep == 1 else kept_time_steps(kept, eta, keep),
    )
    return (traj, carry) if return_carry else traj


def _thin(outs: list[np.ndarray], done: int, eta: int, keep: int) -> list[np.ndarray]:
    """One chunk's ``(pos, vel, acc, pred_pos, pred_vel)``: the per-time-step ones
    ``(k, eta, B, m, d)`` flattened to ``(k*eta, B, m, d)`` and cut to the time steps
    that ``keep`` keeps (time step ``done*eta + 1`` first); acc ``(k, B, n, d)`` as is."""
    ps, vs, acc, pps, pvs = outs
    k = acc.shape[0]
    t = done * eta + 1 + np.arange(k * eta)
    mask = None if keep == 1 else (t % keep == 0) | (t % eta == 0)

    def flat(seq: np.ndarray) -> np.ndarray:
        seq = seq.reshape(k * eta, *seq.shape[2:])
        return seq if mask is None else seq[mask]

    return [flat(ps), flat(vs), acc, flat(pps), flat(pvs)]


def make_dynamics(plant: Any, scenario: Scenario, predator_factor: float) -> Dynamics:
    """The run's :class:`Dynamics` for ``plant`` in ``scenario``."""
    return Dynamics(
        plant=plant,
        predator_vmax=float(predator_factor * plant.vmax),
        predator_amax=float(predator_factor * plant.amax),
        has_predator=scenario.has_predator,
    )
