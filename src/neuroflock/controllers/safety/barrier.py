"""The safety filter's barrier: the braking law, its segment and the filter's parameters.

Each agent replaces its nominal acceleration by (nearly) the closest one in the
2-norm that keeps a discrete-time barrier of every pair, obstacle and (best effort)
predator constraint non-negative, using only what it senses: the positions and
velocities of the agents within its sensing radius, the obstacles, the predator.

The barrier is built on each agent's **braking segment**: the straight path its
position sweeps when it brakes with the law :func:`braking_acc` (full ``amax``
against its velocity, and a last control step that stops it exactly), held for
``eta`` steps of the semi-implicit Euler plant. Its length :func:`braking_distance`
is exact for that plant. For a pair,

.. math:: h_{ij} = \\operatorname{dist}(\\mathrm{Seg}_i, \\mathrm{Seg}_j) - D_s,
   \\qquad D_s = d_{min} + \\delta,

and for an obstacle O, :math:`h_{iO} = \\operatorname{dist}(\\mathrm{Seg}_i, O) - D_s`.
Braking keeps every segment inside the previous one, so it keeps every barrier from
decreasing, for all constraints at once: that is the fallback, always feasible.
Each control step the pair's gap is split at its middle along the separating axis
``e`` of the two segments; agent i asks that its positions after each substep and
its next braking segment stay on its side, ``D_s / 2`` (plus half the allowed
decrease) from the middle. If both agents keep their halves, the pair's distance at
every substep is at least ``D_s`` and its next barrier at least ``(1 - gamma) h``.
The argument, its assumptions (sensing radius, slots) and the predator's weaker,
best-effort constraint are in ``docs/safety.md``.

This module holds what both statements of the filter share: the run-time one
(:mod:`neuroflock.controllers.safety.fused`) and the per-agent reference that the tests
hold as its oracle (``tests/safety_reference.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from neuroflock.core.planar import TINY
from neuroflock.core.state import Array, bound_norm

UNCONSTRAINED = 1e6
"""Value of a constraint slot that holds nothing (masked): far on the safe side."""
ROUND_OFF = 1e-4
"""Tolerance of the exact check (float32 round-off; the margin delta absorbs it)."""


@dataclass(frozen=True)
class CBFFilter:
    """Static parameters of the filter (hashable: a jit static argument).

    Lengths in the positions' units, times in time units.
    """

    dim: int
    dt: float
    eta: int
    vmax: float
    amax: float
    dmin: float
    dpred_min: float
    margin: float
    gamma: float
    neighbors: int
    iterations: int
    obstacles: bool
    predator: bool
    pred_vmax: float
    pred_amax: float
    pred_headway: float
    pred_gamma: float
    wind: float = 0.0
    """Bound W on the norm of a disturbance acceleration on each agent (acceleration
    units; ``safety.wind_bound * amax``). Above 0 the filter brakes with ``amax - W``,
    keeps the rest of ``amax`` to cancel its estimate of the disturbance and checks
    every candidate with that estimate added (docs/safety.md, "Under a bounded
    disturbance"); 0: today's filter, bit for bit."""
    sense_pos: float = 0.0
    """Bound on the error of a sensed neighbour's position (length): the filter on the
    agent's own sensing (``safety.sensing = "agent"``; docs/safety.md)."""
    sense_seg: float = 0.0
    """Bound on the Hausdorff distance between a sensed neighbour's braking segment and
    its true one (length)."""
    sense_obs: float = 0.0
    """Bound on the error of a sensed obstacle's position (length)."""
    agent_sensing: bool = False
    """Pairs by per-agent capsules (no agreement between the two agents' views needed)
    instead of the split of the gap: the agent-sensing filter's form."""

    @property
    def brake_amax(self) -> float:
        """Braking authority: ``amax - wind`` (``amax`` in still air)."""
        return self.amax - self.wind if self.wind > 0 else self.amax

    @property
    def hold(self) -> float:
        """Duration of one control step, ``eta * dt``."""
        return self.eta * self.dt

    @property
    def reach_max(self) -> float:
        """Farthest any point of an agent's next braking segment lies from where it is now."""
        return self.hold * self.vmax + float(braking_distance(self.vmax, self, np))

    @property
    def sensing_radius(self) -> float:
        """Pairs farther apart than this cannot violate the barrier within one step."""
        return self.dmin + self.margin + 2.0 * self.reach_max + self.sense_pos


def braking_acc(vel: Array, f: CBFFilter) -> Array:
    """The braking law ``(..., d)``: ``amax`` against ``vel``, or exactly what stops it."""
    return -bound_norm(vel / f.hold, f.brake_amax)


def braking_distance(speed: Any, f: CBFFilter, xp: Any = jnp) -> Any:
    """Length of the braking segment from ``speed`` (exact for the discrete plant).

    While the speed s at a control step exceeds ``T amax`` (T = eta dt) the law brakes
    at ``amax``: the step moves ``dt (eta s - u eta (eta + 1) / 2)`` with ``u = dt amax``
    and leaves ``s - T amax``; the last step (``r <= T amax``) brakes at ``r / T`` and
    moves ``dt r (eta - 1) / 2``. The sum is continuous in s, and from any state on the
    way the remaining distance is the same formula (the segment shrinks into itself).
    """
    s = xp.maximum(xp.asarray(speed, xp.float32 if xp is jnp else xp.float64), 0.0)
    ta = f.hold * f.brake_amax
    u = f.dt * f.brake_amax
    e = f.eta
    full = xp.maximum(xp.ceil(s / ta) - 1.0, 0.0)
    r = s - full * ta
    dist = e * full * s - e * ta * full * (full - 1.0) / 2.0 - full * u * e * (e + 1) / 2.0
    return f.dt * (dist + r * (e - 1) / 2.0)


def segment_lipschitz(f: CBFFilter) -> float:
    """Lipschitz constant of ``v -> S(|v|) v / |v|`` on ``|v| <= vmax`` (time units): a
    velocity error ``e`` moves a braking segment's far end by at most ``L e``.

    ``S`` is piecewise linear and convex (each control step of braking adds ``eta dt``
    to its slope), so both the radial derivative ``S'`` and the tangential one ``S(s) /
    s`` are at most the slope of the piece beyond ``vmax``: the chord over ``[vmax,
    vmax + T a_b]`` bounds them.
    """
    ta = f.hold * f.brake_amax
    top = float(braking_distance(f.vmax + ta, f, np)) - float(braking_distance(f.vmax, f, np))
    return top / ta


def closest_params(a: Array, b: Array, c: Array, e: Array, f: Array) -> tuple[Array, Array]:
    """The parameters ``(s, t)`` in [0, 1] of the closest points of two segments from
    their dot products (``a = d1.d1, e = d2.d2, b = d1.d2, c = d1.r, f = d2.r``, ``r =
    p1 - p2``); shared by :func:`_segment_points` and :func:`_vsegment_points`.
    Degenerate segments (points) are handled and every divisor is made safe by ``max``,
    not ``where(cond, x, 1)``: XLA may read a condition at its boundary differently in
    two kernels (one contracting ``x*x + y*y`` to an FMA), and ``max`` leaves no branch to
    disagree on; in the branch taken the divisor is the value itself."""
    eps = 1e-10
    a_ok, e_ok = a > eps, e > eps
    sa = jnp.maximum(a, eps)  # = a wherever a_ok, the only place it is used
    se = jnp.maximum(e, eps)
    denom = a * e - b * b
    # Non-parallel: the general formula. Nearly parallel (either reading of the guard):
    # any s in [0, 1] gives a closest pair after the clamps below, to within the angle
    # times the length.
    thresh = eps * a * e + TINY
    s_gen = jnp.where(denom > thresh, (b * f - c * e) / jnp.maximum(denom, thresh), 0.0)
    s_gen = jnp.clip(s_gen, 0.0, 1.0)
    t_gen = (b * s_gen + f) / se
    s_gen = jnp.where(t_gen < 0.0, jnp.clip(-c / sa, 0.0, 1.0), s_gen)
    s_gen = jnp.where(t_gen > 1.0, jnp.clip((b - c) / sa, 0.0, 1.0), s_gen)
    t_gen = jnp.clip(t_gen, 0.0, 1.0)
    s = jnp.where(a_ok, jnp.where(e_ok, s_gen, jnp.clip(-c / sa, 0.0, 1.0)), 0.0)
    t = jnp.where(e_ok, jnp.where(a_ok, t_gen, jnp.clip(f / se, 0.0, 1.0)), 0.0)
    return s, t


def reach(speed: Array, f: CBFFilter) -> Array:
    """Bound on how far an agent's next braking segment reaches from where it is now."""
    s1 = jnp.minimum(speed + f.hold * (f.amax + f.wind), f.vmax)
    return f.hold * s1 + braking_distance(s1, f)
