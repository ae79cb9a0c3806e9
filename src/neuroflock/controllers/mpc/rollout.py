"""The MPC prediction: the point mass rolled over the horizon, and its reverse sweep.

Vectors in the planar layout (:mod:`neuroflock.core.planar`), ``(T, ..., n)`` per
component; the reverse sweep (:func:`rollback`) pulls the stage costs' gradients back
onto the accelerations (the hand-derived gradient of :mod:`neuroflock.controllers.mpc`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from neuroflock.core.planar import Vec
from neuroflock.core.planar import add as _add
from neuroflock.core.planar import dot as _dot
from neuroflock.core.state import Array
from neuroflock.plants.point_mass import PointMass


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


def substeps(p: Vec, v: Vec, a: Vec, dt: float, eta: int, vmax: float) -> tuple:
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


def substeps_back(gp: Vec, gv: Vec, tape: list, dt: float, vmax: float) -> tuple[Vec, Vec, Vec]:
    """Reverse sweep of :func:`substeps`: cotangents of ``(p, v)`` after -> before, and ``a``.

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
        p, v, tape = substeps(*c, a, plant.dt, plant.eta, plant.vmax)
        return (p, v), (p, tape)

    _, (P, tape) = jax.lax.scan(body, (p0, v0), acc)
    return P, tape


def rollback(G: Vec, tape: Any, plant: PointMass) -> Vec:
    """Gradient wrt the accelerations ``(T, ..., n)`` given ``G = dC/dP`` ``(T, ..., n)``."""

    def body(c: tuple, inp: tuple) -> tuple:
        gp, gv = c
        g, tp = inp
        gp, gv, ga = substeps_back(_add(gp, g), gv, tp, plant.dt, plant.vmax)
        return (gp, gv), ga

    zero = tuple(jnp.zeros_like(g[0]) for g in G)
    return jax.lax.scan(body, (zero, zero), (G, tape), reverse=True)[1]
