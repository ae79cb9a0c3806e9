"""The planar layout: a vector held as one array per spatial component.

A vector quantity of ``d`` components is a tuple of ``d`` arrays of one shape
(:data:`Vec`: ``x`` and ``y`` arrays of shape ``(T, B, n)`` in the MPC controllers,
``(B, n, K)`` in the safety filter), instead of one array with a trailing axis of 2 or
3. A sum over that short axis is an XLA reduction, each its own loop over memory; per
component it is an add, and a whole computation fuses into a few loops. The cost
gradients (:mod:`neuroflock.costs.gradients`), the MPC controllers and the run-time
safety filter (:mod:`neuroflock.controllers.safety.fused`) all use this one kit.
"""

from __future__ import annotations

import jax.numpy as jnp

from neuroflock.core.state import Array

Vec = tuple[Array, ...]
"""One array per spatial component (the planar layout), all of the same shape."""

TINY = 1e-12
"""Squared norms at or below this are ~0: :func:`unit` takes its fallback there."""


def planes(a: Array) -> Vec:
    """``(..., d)`` -> one ``(...)`` array per component."""
    return tuple(a[..., k] for k in range(a.shape[-1]))


def dot(a: Vec, b: Vec) -> Array:
    """Componentwise dot product of two planar vectors."""
    out = a[0] * b[0]
    for ak, bk in zip(a[1:], b[1:], strict=True):
        out = out + ak * bk
    return out


def add(a: Vec, b: Vec) -> Vec:
    """Sum of two planar vectors."""
    return tuple(ak + bk for ak, bk in zip(a, b, strict=True))


def sub(a: Vec, b: Vec) -> Vec:
    """Difference ``a - b`` of two planar vectors."""
    return tuple(ak - bk for ak, bk in zip(a, b, strict=True))


def scale(a: Vec, s: Array | float) -> Vec:
    """``s a`` (``s`` broadcasts against every component)."""
    return tuple(ak * s for ak in a)


def where(c: Array, a: Vec, b: Vec) -> Vec:
    """``a`` where ``c`` holds, else ``b``, per component."""
    return tuple(jnp.where(c, ak, bk) for ak, bk in zip(a, b, strict=True))


# The guards below take safe denominators by `max`, not by `where(cond, x, 1)`: XLA
# copies a cheap elementwise value such as `sq` into every fusion that reads it, and
# LLVM may contract `x*x + y*y` to an FMA in one copy and not in another, so a
# condition at its boundary (a bounded vector's `sq` is at `limit**2` by construction)
# can read true in one kernel and false in the next. With `where(over, sq, 1)` that
# once scaled an already bounded acceleration by 1.5; with `max` both readings give
# the same value to an ulp. Where the condition holds consistently, the values are
# those of the trailing-axis helpers bit for bit (`max(sq, c) == sq` there).


def unit(x: Vec, fallback: Vec | tuple[float, ...]) -> Vec:
    """``x / |x|`` (``fallback`` where ``|x|^2 <= TINY``), without the norm."""
    sq = dot(x, x)
    norm = jnp.sqrt(jnp.maximum(sq, TINY))
    return tuple(jnp.where(sq > TINY, a / norm, b) for a, b in zip(x, fallback, strict=True))


def bound(x: Vec, limit: float) -> Vec:
    """:func:`neuroflock.core.state.bound_norm` on components, for vectors whose squared
    norm is finite (velocities and bounded accelerations: the overflow branch never
    applies).

    The same values and derivatives (the identity unless over the limit: a
    linearisation at a bounded point, which sits on the limit, depends on it); a kernel
    that reads ``over`` differently from another still gets a scale within an ulp of 1
    there, since ``limit / sqrt(max(sq, limit**2))`` is 1 below it."""
    sq = dot(x, x)
    s = jnp.where(sq > limit * limit, limit / jnp.sqrt(jnp.maximum(sq, limit * limit)), 1.0)
    return tuple(a * s for a in x)
