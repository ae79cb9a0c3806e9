"""Signed distance of 2D points to the obstacles, written once for NumPy and JAX.

Obstacles are rows ``[kind, cx, cy, p1, p2, theta]`` (``(..., M, 6)``): kind 0 a circle
of radius ``p1``, kind 1 a rectangle of half sides ``p1``, ``p2`` rotated by ``theta``
(radians), kind -1 padding. The functions take the array module ``xp`` (``numpy`` or
``jax.numpy``), so the float64 metrics (:mod:`neuroflock.spatial.metrics`), the obstacle
helpers of :mod:`neuroflock.scenarios.obstacles` and the jitted MPC cost terms share one
formula. Units: lengths throughout.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import jax
import numpy as np

FAR: float = 1e6
"""Distance reported for padding rows in the controllers and features (finite, so
values and gradients stay finite)."""


def _rsqrt(xp: ModuleType) -> Any:
    # XLA has a native reciprocal square root; NumPy has none.
    return jax.lax.rsqrt if xp is not np else lambda a: 1.0 / np.sqrt(a)


def obstacle_distance(
    px: Any, py: Any, obstacles: Any, *, xp: ModuleType, pad: float = FAR, grad: bool = True
) -> tuple[Any, ...]:
    """Signed distance of points to every obstacle and its gradient, planar layout.

    Args:
      px, py: ``(...)`` point coordinates (length).
      obstacles: ``(..., M, 6)``, leading axes broadcasting against ``px``'s.
      xp: the array module, ``numpy`` or ``jax.numpy``.
      pad: distance reported for padding rows (gradient 0).
      grad: also return the gradient wrt the point.
    Returns:
      ``(dist,)`` or ``(dist, gx, gy)``, each ``(..., M)``: signed distance (negative
      inside) and its gradient. Where the direction is undefined (a circle's centre) the
      gradient is 0.
    """
    rsqrt = _rsqrt(xp)
    kind, cx, cy, p1, p2, th = (obstacles[..., k] for k in range(6))
    pad_row = kind < -0.5
    rect = kind > 0.5
    dx = px[..., None] - cx
    dy = py[..., None] - cy
    tiny = float(xp.finfo(dx.dtype).tiny)
    # Circle: |p - c| - r, gradient the unit vector (zero at the centre).
    sq = dx * dx + dy * dy
    nz = sq > tiny
    inv = rsqrt(xp.where(nz, sq, 1.0))
    dist_c = xp.where(nz, sq * inv, 0.0) - p1
    # Rectangle in its local frame q = R^T (p - c); e > 0 beyond a pair of faces.
    cos, sin = xp.cos(th), xp.sin(th)
    qx = cos * dx + sin * dy
    qy = -sin * dx + cos * dy
    ex = xp.abs(qx) - p1
    ey = xp.abs(qy) - p2
    mx, my = xp.maximum(ex, 0.0), xp.maximum(ey, 0.0)
    osq = mx * mx + my * my
    onz = osq > tiny
    oinv = rsqrt(xp.where(onz, osq, 1.0))
    emax = xp.maximum(ex, ey)
    dist_r = xp.where(onz, osq * oinv, 0.0) + xp.minimum(emax, 0.0)
    dist = xp.where(pad_row, pad, xp.where(rect, dist_r, dist_c))
    if not grad:
        return (dist,)
    gcx = xp.where(nz, dx * inv, 0.0)
    gcy = xp.where(nz, dy * inv, 0.0)
    inside = emax < 0.0
    dex = xp.where(onz, mx * oinv, 0.0) + xp.where(inside & (ex > ey), 1.0, 0.0)
    dey = xp.where(onz, my * oinv, 0.0) + xp.where(inside & (ey > ex), 1.0, 0.0)
    gqx = xp.sign(qx) * dex
    gqy = xp.sign(qy) * dey
    grx = cos * gqx - sin * gqy
    gry = sin * gqx + cos * gqy
    gx = xp.where(pad_row, 0.0, xp.where(rect, grx, gcx))
    gy = xp.where(pad_row, 0.0, xp.where(rect, gry, gcy))
    return dist, gx, gy


def signed_distance(pos: Any, obstacles: Any, *, xp: ModuleType, pad: float = FAR) -> Any:
    """Signed distance ``(..., n, M)`` of points ``pos (..., n, 2)`` to ``obstacles (..., M, 6)``.

    The natural-layout form of :func:`obstacle_distance` (same values); differentiable
    with ``jax.grad`` when ``xp`` is ``jax.numpy``.
    """
    return obstacle_distance(
        pos[..., 0], pos[..., 1], obstacles[..., None, :, :], xp=xp, pad=pad, grad=False
    )[0]
