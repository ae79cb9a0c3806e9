"""The predator inside the MPC prediction: its pursuit rule (or constant velocity) and
the rule's reverse sweep, in the planar layout."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from neuroflock.controllers.mpc.rollout import substeps, substeps_back
from neuroflock.core.planar import Vec
from neuroflock.core.planar import add as _add
from neuroflock.core.planar import dot as _dot
from neuroflock.plants.point_mass import PointMass


def constant_velocity(p: Vec, v: Vec, horizon: int, cdt: float) -> Vec:
    """Positions ``(T, ...)`` after each control step at constant velocity, from ``(...)``."""
    steps = cdt * jnp.arange(1, horizon + 1, dtype=p[0].dtype)
    steps = steps.reshape(horizon, *(1,) * p[0].ndim)
    return tuple(pk + steps * vk for pk, vk in zip(p, v, strict=True))


def pursuit(
    pred: tuple[Vec, Vec, Vec], cent: Vec, plant: PointMass, vmax: float, amax: float
) -> tuple[Vec, Any]:
    """The predator's pursuit rule rolled over the horizon, in the planar layout.

    At the start of each control step the predator accelerates at ``amax`` toward the
    centroid it chases (keeping its previous acceleration where the direction has zero
    length), then holds it for the eta substeps of the point mass under its speed
    bound ``vmax``: :func:`neuroflock.scenarios.predator.pursuit_acceleration` and the
    world's step, written per component so CMPC's reverse sweep can run through it
    (``tests/test_mpc.py`` checks the two agree step by step).

    Args:
      pred: the predator's position (m), velocity (m / time) and last acceleration
        (m / time^2), ``(..., P)`` per component (P = 0 or 1).
      cent: the centroid it chases at the start of each control step, ``(T, ..., 1)``
        per component, m.
      plant: the prediction's point mass (``dt``, ``eta``).
      vmax, amax: the predator's speed and acceleration bounds.
    Returns:
      ``(Q, tape)``: positions after each control step ``(T, ..., P)`` per component,
      and the tape :func:`pursuit_back` pulls back through.
    """

    def body(c: tuple, cen: Vec) -> tuple:
        pp, pv, pa = c
        delta = tuple(ck - q for ck, q in zip(cen, pp, strict=True))
        dsq = _dot(delta, delta)
        nz = dsq > 1e-12
        inv = jax.lax.rsqrt(jnp.where(nz, dsq, 1.0))
        a = tuple(jnp.where(nz, amax * dk * inv, ak) for dk, ak in zip(delta, pa, strict=True))
        pp, pv, sub = substeps(pp, pv, a, plant.dt, plant.eta, vmax)
        return (pp, pv, a), (pp, (delta, nz, inv, sub))

    _, (Q, tape) = jax.lax.scan(body, pred, cent)
    return Q, tape


def pursuit_back(GQ: Vec, tape: Any, n: int, plant: PointMass, vmax: float, amax: float) -> Vec:
    """Pull ``dC/dQ`` back through the pursuit rule (:func:`pursuit`'s ``tape``) onto the
    ``n`` agents whose centroid it chases: ``(T, B, 1)`` per component. ``vmax``, ``amax``:
    the predator's bounds."""

    def body(c: tuple, inp: tuple) -> tuple:
        gpp, gpv, carry = c
        gq, (delta, nz, inv, sub) = inp
        gpp, gpv, ga = substeps_back(_add(gpp, gq), gpv, sub, plant.dt, vmax)
        ga = _add(ga, carry)
        # a = amax delta / |delta| (Jacobian amax / |delta| (I - dhat dhat^T)), or the
        # previous acceleration when delta vanishes.
        proj = _dot(delta, ga) * inv * inv
        gdelta = tuple(
            jnp.where(nz, amax * inv * (g - proj * dk), 0.0)
            for g, dk in zip(ga, delta, strict=True)
        )
        carry = tuple(jnp.where(nz, 0.0, g) for g in ga)
        gpp = tuple(g - gd for g, gd in zip(gpp, gdelta, strict=True))
        gc = tuple(jnp.sum(gd, axis=-1, keepdims=True) / n for gd in gdelta)
        return (gpp, gpv, carry), gc

    zero = tuple(jnp.zeros_like(g[0]) for g in GQ)
    gc = jax.lax.scan(body, (zero, zero, zero), (GQ, tape), reverse=True)[1]
    # Step t's centroid is that of P[t - 1]; step 0's is the constant p0.
    return tuple(jnp.concatenate([g[1:], jnp.zeros_like(g[:1])]) for g in gc)
