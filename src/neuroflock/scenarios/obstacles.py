"""2D obstacles: signed distances, closest boundary points and seeded layouts.

Encoding (shared contract with the rest of ``neuroflock``): obstacles for a batch of flocks are
a float array of shape ``(..., M, 6)``, each row ``[kind, cx, cy, p1, p2, theta]``:

* ``kind == 0``: circle with centre ``(cx, cy)`` and radius ``p1`` (``p2`` and ``theta`` ignored);
* ``kind == 1``: rectangle with centre ``(cx, cy)``, half side lengths ``p1`` (local x) and ``p2``
  (local y), rotated counter-clockwise by ``theta`` radians;
* ``kind == -1``: padding (no obstacle). Padding rows behave as infinitely far away: their
  distance is the finite constant :data:`FAR` and their "closest point" is the query position
  itself, so values and gradients stay finite.

All lengths share the units of the agent positions. The JAX functions are jittable and
differentiable wrt the positions; :func:`generate_layout` and :func:`pad_obstacles` are NumPy
helpers meant to run outside ``jit``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from neuroflock.core.geometry import FAR, signed_distance

KIND_PAD: int = -1
KIND_CIRCLE: int = 0
KIND_RECT: int = 1

# Layout band geometry (units of length): the band starts this far beyond the start box's far
# corner, ends this far before the target, and spans +-BAND_HALF_WIDTH laterally.
BAND_START_MARGIN: float = 8.0
BAND_END_MARGIN: float = 12.0
BAND_HALF_WIDTH: float = 22.0
# Lateral widening factor applied whenever ``max_tries`` consecutive candidates are rejected.
_WIDEN_FACTOR: float = 1.25
_MAX_WIDENINGS: int = 100


def _safe_norm(x: Array, y: Array, tiny: float) -> tuple[Array, Array]:
    """Euclidean norm of ``(x, y)`` with a finite gradient at the origin ("double where").

    Returns ``(norm, nonzero)``; where ``nonzero`` is False the norm is exactly 0 and its
    gradient is 0 instead of NaN.
    """
    sq = x * x + y * y
    nonzero = sq > tiny
    norm = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)
    return norm, nonzero


def signed_distance_and_closest(pos: ArrayLike, obstacles: ArrayLike) -> tuple[Array, Array]:
    """Signed distance from every agent to every obstacle boundary, and the closest point.

    Args:
        pos: agent positions, shape ``(..., n, 2)`` (length).
        obstacles: encoded obstacles, shape ``(..., M, 6)``; leading dims broadcast against
            those of ``pos`` (normally identical).

    Returns:
        ``(dist, closest)`` with ``dist`` of shape ``(..., n, M)`` (length; positive outside,
        negative inside, :data:`FAR` for padding) and ``closest`` of shape ``(..., n, M, 2)``,
        the closest point on the obstacle boundary (length). For a point inside a rectangle the
        closest point is on the nearest edge; at a circle's exact centre it is ``c + (r, 0)``.
        For padding rows ``closest`` is the agent position itself.

    Gradients wrt ``pos`` are finite everywhere (circle centres, boundaries, corners, padding).
    """
    pos = jnp.asarray(pos)
    obstacles = jnp.asarray(obstacles)
    dtype = jnp.result_type(pos, obstacles, jnp.float32)
    pos = pos.astype(dtype)
    obstacles = obstacles.astype(dtype)
    tiny = float(jnp.finfo(dtype).tiny)

    kind = obstacles[..., 0]
    is_pad = kind < -0.5
    is_rect = kind > 0.5
    # Zero the parameters (not the kind) of padding rows so that garbage there can never
    # leak NaN into the (discarded) branches' gradients.
    params = jnp.arange(6) > 0
    obs = jnp.where(is_pad[..., None] & params, 0.0, obstacles)

    # Broadcast to (..., n, M): agents along axis -2, obstacles along axis -1.
    px = pos[..., :, None, 0]
    py = pos[..., :, None, 1]
    cx = obs[..., None, :, 1]
    cy = obs[..., None, :, 2]
    p1 = obs[..., None, :, 3]
    p2 = obs[..., None, :, 4]
    theta = obs[..., None, :, 5]
    dx = px - cx
    dy = py - cy

    # The signed distance is the shared one (core.geometry); only the closest points are
    # computed here. Circle: the direction is undefined at the centre, so pick +x there.
    dist = signed_distance(pos, obs, xp=jnp)
    norm_c, nz_c = _safe_norm(dx, dy, tiny)
    inv_c = 1.0 / jnp.where(nz_c, norm_c, 1.0)
    ux = jnp.where(nz_c, dx * inv_c, 1.0)
    uy = jnp.where(nz_c, dy * inv_c, 0.0)
    close_cx = cx + p1 * ux
    close_cy = cy + p1 * uy

    # Rectangle: work in the local frame q = R(theta)^T (p - c).
    cos_t = jnp.cos(theta)
    sin_t = jnp.sin(theta)
    qx = cos_t * dx + sin_t * dy
    qy = -sin_t * dx + cos_t * dy
    ex = jnp.abs(qx) - p1  # > 0: beyond the local-x faces
    ey = jnp.abs(qy) - p2
    inside = jnp.maximum(ex, ey) <= 0.0
    sx = jnp.where(qx >= 0.0, 1.0, -1.0)
    sy = jnp.where(qy >= 0.0, 1.0, -1.0)
    snap_x = ex >= ey  # inside: the local-x face is the nearest edge
    lx = jnp.where(inside, jnp.where(snap_x, sx * p1, qx), jnp.clip(qx, -p1, p1))
    ly = jnp.where(inside, jnp.where(snap_x, qy, sy * p2), jnp.clip(qy, -p2, p2))
    close_rx = cx + cos_t * lx - sin_t * ly
    close_ry = cy + sin_t * lx + cos_t * ly

    close_x = jnp.where(is_rect[..., None, :], close_rx, close_cx)
    close_y = jnp.where(is_rect[..., None, :], close_ry, close_cy)
    close_x = jnp.where(is_pad[..., None, :], px, close_x)
    close_y = jnp.where(is_pad[..., None, :], py, close_y)
    return dist, jnp.stack([close_x, close_y], axis=-1)


def nearest_obstacle(pos: ArrayLike, obstacles: ArrayLike) -> tuple[Array, Array]:
    """Nearest obstacle boundary for every agent.

    Args:
        pos: agent positions, shape ``(..., n, 2)`` (length).
        obstacles: encoded obstacles, shape ``(..., M, 6)``; ``M`` may be 0.

    Returns:
        ``(dist, point)``: the minimum signed distance over obstacles, shape ``(..., n)``
        (length), and the corresponding closest boundary point, shape ``(..., n, 2)``. With no
        obstacles (``M == 0``) or only padding rows, ``dist == FAR`` and ``point`` is the agent's
        own position, so that the relative vector ``point - pos`` used by the feature encoder is
        exactly zero.
    """
    pos = jnp.asarray(pos)
    obstacles = jnp.asarray(obstacles)
    dtype = jnp.result_type(pos, obstacles, jnp.float32)
    pos = pos.astype(dtype)
    batch = jnp.broadcast_shapes(pos.shape[:-2], obstacles.shape[:-2])
    pos = jnp.broadcast_to(pos, (*batch, *pos.shape[-2:]))
    if obstacles.shape[-2] == 0:
        return jnp.full(pos.shape[:-1], FAR, dtype), pos

    dist, closest = signed_distance_and_closest(pos, obstacles)
    idx = jnp.argmin(dist, axis=-1)
    dmin = jnp.take_along_axis(dist, idx[..., None], axis=-1)[..., 0]
    point = jnp.take_along_axis(closest, idx[..., None, None], axis=-2)[..., 0, :]
    # Padding already reports the own position; this also covers real obstacles beyond FAR.
    point = jnp.where((dmin >= FAR)[..., None], pos, point)
    return jnp.minimum(dmin, FAR), point


def bounding_radius(obstacles: np.ndarray) -> np.ndarray:
    """Radius of each obstacle's bounding circle about its centre.

    Args:
        obstacles: encoded obstacles, shape ``(..., 6)``.

    Returns:
        Shape ``(...)`` (length): ``p1`` for circles, ``hypot(p1, p2)`` for rectangles, 0 for
        padding.
    """
    obstacles = np.asarray(obstacles, dtype=float)
    kind = obstacles[..., 0]
    r = np.where(kind > 0.5, np.hypot(obstacles[..., 3], obstacles[..., 4]), obstacles[..., 3])
    return np.where(kind < -0.5, 0.0, r)


def generate_layout(
    rng: np.random.Generator,
    count: int,
    *,
    dmin: float = 2.0,
    start_half: float = 15.0,
    target: tuple[float, float] = (49.5, 49.5),
    max_tries: int = 10000,
) -> np.ndarray:
    """Random obstacle layout in a band across the flock's path from start box to target.

    Kinds are circle / rectangle with probability 1/2 each; circle radii are uniform in
    ``[1.5, 3]``, rectangle full sides uniform in ``[2, 6]`` (half sides ``[1, 3]``) and angles
    uniform in ``[0, pi)``. With ``u = target / |target|`` and ``w`` its left perpendicular,
    centres have along-``u`` coordinate uniform in
    ``[start_half * sqrt(2) + 8, |target| - 12]`` and lateral coordinate uniform in ``[-L, L]``,
    ``L = 22`` initially. A candidate is rejected if its bounding circle is closer than
    ``2 * dmin`` to that of any obstacle already placed, so gaps wide enough to pass remain.
    After ``max_tries`` consecutive rejections ``L`` grows by 25 % and placement continues.

    Args:
        rng: NumPy generator; the same seed gives an identical layout.
        count: number of obstacles, ``>= 0``.
        dmin: safety distance (length); the minimum gap between bounding circles is ``2*dmin``.
        start_half: half side of the square start box ``[-start_half, start_half]^2`` (length).
        target: flock target position (length).
        max_tries: consecutive rejections tolerated before widening the band.

    Returns:
        Float array of shape ``(count, 6)`` in the obstacle encoding (no padding rows).

    Raises:
        ValueError: for ``count < 0``, ``dmin < 0``, ``max_tries < 1`` or a target too close to
            the start box to fit a band.
        RuntimeError: if placement still fails after 100 widenings (not expected in practice).
    """
    if count < 0:
        raise ValueError(f"generate_layout: count must be >= 0, got {count}")
    if dmin < 0:
        raise ValueError(f"generate_layout: dmin must be >= 0, got {dmin}")
    if max_tries < 1:
        raise ValueError(f"generate_layout: max_tries must be >= 1, got {max_tries}")
    tx, ty = float(target[0]), float(target[1])
    t_norm = math.hypot(tx, ty)
    s_lo = start_half * math.sqrt(2.0) + BAND_START_MARGIN
    s_hi = t_norm - BAND_END_MARGIN
    if s_hi <= s_lo:
        raise ValueError(
            f"generate_layout: target at distance {t_norm:.3g} is too close to the start box "
            f"(half side {start_half:.3g}) for an obstacle band [{s_lo:.3g}, {s_hi:.3g}]"
        )
    ux, uy = tx / t_norm, ty / t_norm
    wx, wy = -uy, ux

    layout = np.zeros((count, 6))
    radii = np.zeros(count)
    half_width = BAND_HALF_WIDTH
    placed = 0
    failures = 0
    widenings = 0
    while placed < count:
        if rng.random() < 0.5:
            radius = rng.uniform(1.5, 3.0)
            row = [KIND_CIRCLE, 0.0, 0.0, radius, 0.0, 0.0]
            r_bound = radius
        else:
            hx, hy = rng.uniform(1.0, 3.0, size=2)
            row = [KIND_RECT, 0.0, 0.0, hx, hy, rng.uniform(0.0, math.pi)]
            r_bound = math.hypot(hx, hy)
        s = rng.uniform(s_lo, s_hi)
        lat = rng.uniform(-half_width, half_width)
        row[1] = s * ux + lat * wx
        row[2] = s * uy + lat * wy
        gaps = (
            np.hypot(layout[:placed, 1] - row[1], layout[:placed, 2] - row[2])
            - radii[:placed]
            - r_bound
        )
        if np.all(gaps >= 2.0 * dmin):
            layout[placed] = row
            radii[placed] = r_bound
            placed += 1
            failures = 0
            continue
        failures += 1
        if failures >= max_tries:
            # The band is saturated: widen it laterally (the flock can still detour around).
            widenings += 1
            if widenings > _MAX_WIDENINGS:
                raise RuntimeError(f"generate_layout: could not place {count} obstacles")
            half_width *= _WIDEN_FACTOR
            failures = 0
    return layout


def pad_obstacles(layouts: list[np.ndarray]) -> np.ndarray:
    """Stack layouts with different obstacle counts into one padded batch.

    Args:
        layouts: ``B`` arrays of shapes ``(M_b, 6)`` (empty arrays count as ``M_b = 0``).

    Returns:
        Float array of shape ``(B, max_b M_b, 6)``; missing rows are padding
        ``[-1, 0, 0, 0, 0, 0]``.

    Raises:
        ValueError: if a non-empty layout is not of shape ``(M, 6)``.
    """
    arrays = []
    for b, a in enumerate(layouts):
        a = np.asarray(a, dtype=float)
        if a.size == 0:
            a = a.reshape(0, 6)
        if a.ndim != 2 or a.shape[1] != 6:
            raise ValueError(f"pad_obstacles: layout {b} has shape {a.shape}, expected (M, 6)")
        arrays.append(a)
    m_max = max((a.shape[0] for a in arrays), default=0)
    out = np.zeros((len(arrays), m_max, 6))
    out[:, :, 0] = KIND_PAD
    for b, a in enumerate(arrays):
        out[b, : a.shape[0]] = a
    return out
