"""Delay compensation: what a controller predicts of what it senses late (issue #42).

Under ``[perturb] delay = k`` every observation is ``k`` control steps old
(:mod:`neuroflock.controllers.perturb`). With ``[perturb] predict`` other than ``none``
the observer moves each delayed thing on to now before its controller sees it:

- what it commanded itself (an agent's own state in a local view; every agent's state
  in a centralized controller's broadcast): rolled through the point-mass plant with
  the commands it issued in the last ``k`` steps (:func:`roll_forward`), exact in still
  air without a safety filter (the filter's corrections and the wind are what it does
  not know);
- what it only senses (neighbours, the predator): ``constant_velocity`` moves each by
  its sensed velocity times its age (:func:`extrapolate`). Obstacles do not move.

The age is ``min(step, k)`` control steps: before ``k`` steps have passed the
observation is the initial state, as old as the run.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from neuroflock.core.state import Array
from neuroflock.plants.point_mass import PointMass, point_mass_substeps


class Ahead(NamedTuple):
    """What a prediction needs at one control step (a pytree of arrays)."""

    cmds: Array
    """``(k, B, n, d)`` the observer's last ``k`` commands, newest first (zeros before
    the run had issued them)."""
    age: Array
    """int32 scalar: control steps between the observation and now, ``min(step, k)``."""
    older_vel: Array | None = None
    """``(B, n, d)`` the true velocities one control step before the observation
    (``constant_acceleration`` only: the sensed ones are drawn from them)."""


def push(cmds: Array, acc: Array) -> Array:
    """``cmds (k, B, n, d)`` with ``acc (B, n, d)`` the newest, the oldest dropped."""
    return jnp.concatenate([acc[None], cmds[:-1]])


def roll_forward(plant: PointMass, pos: Array, vel: Array, ahead: Ahead) -> tuple[Array, Array]:
    """``(pos, vel)`` ``(B, n, d)`` observed ``ahead.age`` steps ago, moved to now
    through ``plant`` by the commands issued since (bounded as the plant bounds them).
    Slot ``i`` of ``ahead.cmds`` (issued ``i + 1`` steps ago) is applied, oldest first,
    when ``i < age``."""
    k = ahead.cmds.shape[0]

    def one(carry: tuple[Array, Array], i: Array) -> tuple[tuple[Array, Array], None]:
        p, v = carry
        p2, v2, _, _ = point_mass_substeps(
            p, v, ahead.cmds[i], dt=plant.dt, eta=plant.eta, vmax=plant.vmax, amax=plant.amax
        )
        use = i < ahead.age
        return (jnp.where(use, p2, p), jnp.where(use, v2, v)), None

    (pos, vel), _ = jax.lax.scan(one, (pos, vel), jnp.arange(k - 1, -1, -1))
    return pos, vel


def extrapolate(plant: PointMass, pos: Array, vel: Array, ahead: Ahead) -> Array:
    """``pos (..., d)`` sensed ``ahead.age`` steps ago moved on by its sensed velocity
    ``vel (..., d)`` at constant velocity (``age * eta * dt`` time units)."""
    horizon = ahead.age.astype(pos.dtype) * (plant.eta * plant.dt)
    return pos + horizon * vel


def neighbours_now(
    predict: str, plant: PointMass, seen: tuple, own: tuple, ahead: Ahead
) -> tuple[Array, Array]:
    """Sensed neighbours ``seen = (pos, vel, vel a step earlier)`` ``(B, n, V, d)``
    moved to now.

    ``constant_velocity``: each by its own velocity. ``constant_acceleration``: each
    keeps the acceleration of its last step, ``(vel - vel earlier) / (eta dt)``, through
    the plant's ``age * eta`` Euler steps (unbounded). ``relative_velocity``: each keeps
    its velocity relative to the observer, whose motion since is known (``own = (pos
    then, vel then, pos now, vel now)``, each ``(B, n, 1, d)``): the neighbours are taken
    to have accelerated as the observer did, the common mode of a flock's turns.
    """
    pos, vel, earlier = seen
    moved = extrapolate(plant, pos, vel, ahead)
    if predict == "constant_velocity":
        return moved, vel
    if predict == "constant_acceleration":
        acc = (vel - earlier) / (plant.eta * plant.dt)
        m = ahead.age.astype(pos.dtype) * plant.eta  # Euler steps since
        return moved + (plant.dt**2 * m * (m + 1) / 2) * acc, vel + (plant.dt * m) * acc
    p0, v0, p1, v1 = own
    return moved + (p1 - extrapolate(plant, p0, v0, ahead)), vel + (v1 - v0)
