"""A disturbance observer per agent, fed forward (issue #42, docs/robustness.md).

Wind and a steady actuation bias are accelerations the plant adds to the bounded
command (:class:`~neuroflock.controllers.perturb.Disturbed`). An agent can measure them:
over one control step the change of its own velocity is ``eta dt`` times the command it
applied plus the disturbance (semi-implicit Euler, exactly, while its speed stays under
``vmax``). :class:`Compensated` low-passes that residual,

    w <- w + gain * ((v_now - v_then) / (eta dt) - u_then - w),

and subtracts the estimate from the command of the controller inside it (the sum
bounded by ``amax``, as the plant bounds it). On a constant wind the error of ``w``
shrinks by ``1 - gain`` per control step after the first (``tests/test_latency.py``).
It reads the agent's own velocity as it is (an inertial sensor, not the delayed link
of ``[perturb] delay``) and skips an update while the speed is at the bound, where the
plant's clipping, not a disturbance, slows the agent.

Placed outside the safety filter: it must know the command that was applied, and the
filter's guarantee does not hold under wind either way (docs/safety.md, assumption 5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp

from neuroflock.core.state import Array, FlockState, bound_norm

Params = Any
Carry = Any

AT_BOUND = 0.999
"""Fraction of vmax above which a speed counts as clipped (no update that step)."""


@dataclass(frozen=True)
class Compensated:
    """``inner``'s command minus each agent's estimated disturbance.

    Params: ``inner``'s. Carry: ``(inner carry, estimate (B, n, d), velocity then
    (B, n, d), command then (B, n, d), started (bool scalar))``.
    """

    inner: Any
    gain: float
    amax: float
    vmax: float
    control_dt: float

    @property
    def name(self) -> str:
        return self.inner.name

    def init(self, params: Params, state: FlockState) -> Carry:
        zero = jnp.zeros_like(state.pos)
        started = jnp.zeros((), bool)
        return (self.inner.init(params, state), zero, state.vel, zero, started)

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]:
        inner_carry, w, v_then, u_then, started = carry
        w = jnp.where(started, self.estimate(w, v_then, state.vel, u_then), w)
        acc, inner_carry = self.inner.step(params, state, inner_carry)
        u = bound_norm(acc - w, self.amax)
        return u, (inner_carry, w, state.vel, u, jnp.ones((), bool))

    def estimate(self, w: Array, v_then: Array, v_now: Array, u_then: Array) -> Array:
        """The estimate ``(B, n, d)`` after one control step from ``v_then`` to
        ``v_now`` under the applied command ``u_then``."""
        residual = (v_now - v_then) / self.control_dt - u_then
        top = self.vmax * AT_BOUND
        free = (jnp.linalg.norm(v_now, axis=-1, keepdims=True) < top) & (
            jnp.linalg.norm(v_then, axis=-1, keepdims=True) < top
        )
        return jnp.where(free, w + self.gain * (residual - w), w)


def compensate(controller: Any, params: Params, cfg: Any) -> tuple[Any, Params]:
    """``controller`` behind :class:`Compensated` when ``cfg.perturb.observer`` > 0;
    otherwise unchanged (bit-identical runs)."""
    gain = float(cfg.perturb.observer)
    if gain <= 0:
        return controller, params
    plant = cfg.plant
    wrapped = Compensated(controller, gain, float(plant.amax), float(plant.vmax), plant.control_dt)
    return wrapped, params
