"""Point-mass (double-integrator) plant, paper Eq. 1, in 2D or 3D.

Integration is semi-implicit Euler, as in the authors' code (SPEC section 1):
``v <- bound(v + dt a, vmax); p <- p + dt v``. The commanded acceleration is
bounded in norm by ``amax`` and held for ``eta`` time steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax

from neuroflock.core.state import Array, FlockState, bound_norm


def point_mass_substeps(
    pos: Array,
    vel: Array,
    acc: Array,
    *,
    dt: float,
    eta: int,
    vmax: float,
    amax: float,
    extra: Array | None = None,
) -> tuple[Array, Array, Array, Array]:
    """Hold ``acc`` for ``eta`` steps of a bounded double integrator.

    Args:
      pos, vel: ``(..., d)`` positions (length) and velocities (length / time).
      acc: ``(..., d)`` commanded acceleration; rescaled to norm ``amax`` if over.
      extra: ``(..., d)`` or None: added to the bounded ``acc`` (wind, actuation noise).
    Returns:
      ``(pos, vel, pos_seq, vel_seq)``: the state after ``eta`` steps and the states
      after each step, ``(eta, ..., d)``.
    """
    acc = bound_norm(acc, amax)
    if extra is not None:  # an external acceleration: not capped by the bound
        acc = acc + extra

    def one(carry, _):
        p, v = carry
        v = bound_norm(v + dt * acc, vmax)
        p = p + dt * v
        return (p, v), (p, v)

    (pos, vel), (ps, vs) = jax.lax.scan(one, (pos, vel), None, length=eta)
    return pos, vel, ps, vs


@dataclass(frozen=True)
class PointMass:
    """Bounded double integrator; ``advance`` moves the agents through one control step."""

    dim: int = 2
    dt: float = 0.1
    eta: int = 3
    vmax: float = 2.0
    amax: float = 1.5

    name = "point"

    def init(self, pos: Array, vel: Array) -> tuple:
        """Extra plant state for agents at ``pos``/``vel`` ``(B, n, d)``: none."""
        return ()

    def advance(
        self, state: FlockState, acc: Array, extra: Array | None = None
    ) -> tuple[FlockState, Array, Array]:
        """Apply ``acc`` ``(B, n, d)`` for one control step.

        ``extra`` ``(B, n, d)``: an external acceleration (wind, actuation noise) added
        after ``acc`` is bounded, so the bound does not cap it.
        Returns the new state and the agents' positions and velocities after each
        time step, each ``(eta, B, n, d)``.
        """
        pos, vel, ps, vs = point_mass_substeps(
            state.pos,
            state.vel,
            acc,
            dt=self.dt,
            eta=self.eta,
            vmax=self.vmax,
            amax=self.amax,
            extra=extra,
        )
        return state.replace(pos=pos, vel=vel), ps, vs

    def predict(self, pos: Array, vel: Array, acc_seq: Array) -> tuple[Array, Array]:
        """Prediction model for MPC: positions and velocities after each control step.

        ``acc_seq``: ``(T, ..., d)``; returns ``(T, ..., d)`` twice.
        """

        def one(carry, a):
            p, v = carry
            p, v, _, _ = point_mass_substeps(
                p, v, a, dt=self.dt, eta=self.eta, vmax=self.vmax, amax=self.amax
            )
            return (p, v), (p, v)

        _, (ps, vs) = jax.lax.scan(one, (pos, vel), acc_seq)
        return ps, vs
