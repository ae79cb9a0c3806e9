"""Tests for neuroflock.scenarios.obstacles (signed distances, nearest obstacle, layouts)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.scenarios.obstacles import (
    FAR,
    bounding_radius,
    generate_layout,
    nearest_obstacle,
    pad_obstacles,
    signed_distance_and_closest,
)

CIRCLE = np.array([0.0, 1.0, -2.0, 2.5, 0.0, 0.0])
RECT = np.array([1.0, -1.0, 0.5, 3.0, 1.2, 0.7])
PAD = np.array([-1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
N_BOUNDARY = 20_000


def _boundary(obs: np.ndarray, n: int = N_BOUNDARY) -> tuple[np.ndarray, float]:
    """Dense, uniform-by-arclength samples of an obstacle boundary and their spacing."""
    kind, cx, cy, p1, p2, theta = obs
    if kind == 0:
        t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        pts = np.stack([cx + p1 * np.cos(t), cy + p1 * np.sin(t)], axis=-1)
        return pts, 2.0 * np.pi * p1 / n
    # Walk the rectangle perimeter in the local frame, then rotate.
    perim = 4.0 * (p1 + p2)
    s = np.linspace(0.0, perim, n, endpoint=False)
    corners = np.array([[p1, -p2], [p1, p2], [-p1, p2], [-p1, -p2], [p1, -p2]])
    lengths = np.array([2 * p2, 2 * p1, 2 * p2, 2 * p1])
    edge_start = np.concatenate([[0.0], np.cumsum(lengths)])
    edge = np.minimum(np.searchsorted(edge_start, s, side="right") - 1, 3)
    frac = (s - edge_start[edge]) / lengths[edge]
    local = corners[edge] + frac[:, None] * (corners[edge + 1] - corners[edge])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return local @ rot.T + np.array([cx, cy]), perim / n


def _inside(obs: np.ndarray, pts: np.ndarray) -> np.ndarray:
    kind, cx, cy, p1, p2, theta = obs
    d = pts - np.array([cx, cy])
    if kind == 0:
        return np.hypot(d[:, 0], d[:, 1]) < p1
    qx = np.cos(theta) * d[:, 0] + np.sin(theta) * d[:, 1]
    qy = -np.sin(theta) * d[:, 0] + np.cos(theta) * d[:, 1]
    return (np.abs(qx) < p1) & (np.abs(qy) < p2)


def _on_boundary_error(obs: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """How far each point is from lying exactly on the boundary (analytic, per point)."""
    kind, cx, cy, p1, p2, theta = obs
    d = pts - np.array([cx, cy])
    if kind == 0:
        return np.abs(np.hypot(d[:, 0], d[:, 1]) - p1)
    qx = np.cos(theta) * d[:, 0] + np.sin(theta) * d[:, 1]
    qy = -np.sin(theta) * d[:, 0] + np.cos(theta) * d[:, 1]
    # On the boundary: inside the closed box and at least one coordinate at +-half side.
    box = np.maximum(np.maximum(np.abs(qx) - p1, np.abs(qy) - p2), 0.0)
    face = np.minimum(np.abs(np.abs(qx) - p1), np.abs(np.abs(qy) - p2))
    return box + face


@pytest.mark.parametrize("obs", [CIRCLE, RECT], ids=["circle", "rect"])
def test_signed_distance_matches_brute_force(obs: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-4.5, 4.5, size=(64, 2)) + obs[1:3]
    inside = _inside(obs, pts)
    assert 5 < inside.sum() < 59  # both regimes are exercised

    with jax.enable_x64(True):
        dist, closest = _sdc(jnp.asarray(pts), jnp.asarray(obs[None]))
        dist = np.asarray(dist)[:, 0]
        closest = np.asarray(closest)[:, 0]

    boundary, spacing = _boundary(obs)
    d_all = np.linalg.norm(pts[:, None, :] - boundary[None], axis=-1)
    brute = d_all.min(axis=1)
    brute_pt = boundary[d_all.argmin(axis=1)]

    np.testing.assert_array_equal(dist < 0, inside)
    # Sampled boundary distances over-estimate by at most half the sample spacing.
    np.testing.assert_allclose(np.abs(dist), brute, atol=spacing)
    assert np.all(np.abs(dist) <= brute + 1e-9)
    # The closest point is on the boundary and realises |dist| ...
    assert np.all(_on_boundary_error(obs, closest) < 1e-9)
    np.testing.assert_allclose(np.linalg.norm(pts - closest, axis=-1), np.abs(dist), atol=1e-9)
    # ... and, for outside points (unique minimiser), coincides with the sampled one.
    out = ~inside
    np.testing.assert_allclose(closest[out], brute_pt[out], atol=2 * spacing)


def test_inside_depth_and_nearest_edge() -> None:
    # Axis-aligned 4 x 2 rectangle at the origin rotated by 90 deg: local x is world y.
    rect = np.array([[1.0, 0.0, 0.0, 2.0, 1.0, np.pi / 2]])
    circ = np.array([[0.0, 0.0, 0.0, 2.0, 0.0, 0.0]])
    pts = jnp.array([[0.3, 1.5], [0.0, 0.0]])
    d, c = _sdc(pts, rect)
    np.testing.assert_allclose(d[:, 0], [-0.5, -1.0], atol=1e-6)
    np.testing.assert_allclose(c[0, 0], [0.3, 2.0], atol=1e-6)  # nearest edge is the top one
    assert abs(abs(float(c[1, 0, 0])) - 1.0) < 1e-6  # centre: snaps onto a long side
    d, c = _sdc(pts, circ)
    np.testing.assert_allclose(d[:, 0], [math.hypot(0.3, 1.5) - 2.0, -2.0], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(c[:, 0]), axis=-1), 2.0, atol=1e-6)


@jax.jit
def _dist_sum(pos: jax.Array, obs: jax.Array) -> jax.Array:
    return signed_distance_and_closest(pos, obs)[0].sum()


# Jitted wrappers: op-by-op dispatch of the many small ops would dominate the test time.
_sdc = jax.jit(signed_distance_and_closest)
_nearest = jax.jit(nearest_obstacle)
_grad_dist_sum = jax.jit(jax.grad(_dist_sum))


def test_gradients_finite_at_singular_points() -> None:
    axis_rect = np.array([1.0, 0.0, 0.0, 2.0, 1.0, 0.0])  # exactly representable corners
    obs = jnp.asarray(np.stack([CIRCLE, RECT, PAD, axis_rect]))
    _, cx, cy, p1, p2, th = RECT
    corner = np.array([cx, cy]) + np.array(
        [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
    ) @ np.array([p1, p2])
    specials = [
        CIRCLE[1:3],  # circle centre
        CIRCLE[1:3] + np.array([0.0, CIRCLE[3]]),  # on the circle
        RECT[1:3],  # rectangle centre (local coordinates change sign)
        corner,  # rotated rectangle corner (up to rounding)
        np.zeros(2),  # the padding row's (ignored) centre
        np.array([2.0, 1.0]),  # exact corner of axis_rect
        np.array([1.0, 0.0]),  # inside axis_rect, equidistant from two edges
        np.array([2.0, 0.3]),  # on an edge of axis_rect
    ]
    pos = jnp.asarray(np.stack(specials), dtype=jnp.float32)
    grad = _grad_dist_sum(pos, obs)
    assert np.all(np.isfinite(np.asarray(grad)))
    jac = jax.jit(jax.jacfwd(lambda p: _sdc(p, obs)[1]))(pos)
    assert np.all(np.isfinite(np.asarray(jac)))
    # Padding: FAR, closest = own position, zero gradient.
    dist, closest = _sdc(pos, obs)
    np.testing.assert_array_equal(dist[:, 2], FAR)
    np.testing.assert_array_equal(closest[:, 2], pos)
    pad_only = jnp.asarray(PAD[None])
    np.testing.assert_array_equal(_grad_dist_sum(pos, pad_only), 0.0)


def test_gradients_match_finite_differences() -> None:
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        obs = jnp.asarray(np.stack([CIRCLE, RECT]))
        pos = jnp.asarray(rng.uniform(-5.0, 5.0, size=(6, 2)))
        grad = np.asarray(_grad_dist_sum(pos, obs))
        eps = 1e-6
        fd = np.zeros_like(grad)
        for i in range(pos.shape[0]):
            for k in range(2):
                e = jnp.zeros_like(pos).at[i, k].set(eps)
                fd[i, k] = (_dist_sum(pos + e, obs) - _dist_sum(pos - e, obs)) / (2 * eps)
    np.testing.assert_allclose(grad, fd, atol=1e-6)


def test_nearest_obstacle_picks_minimum_and_batches() -> None:
    rng = np.random.default_rng(2)
    layouts = [np.stack([CIRCLE, RECT, PAD]), np.stack([RECT, PAD, PAD])]
    obs = jnp.asarray(np.stack(layouts))  # (2, 3, 6)
    pos = jnp.asarray(rng.uniform(-6.0, 6.0, size=(2, 5, 2)))
    dist, closest = _sdc(pos, obs)
    dmin, point = _nearest(pos, obs)
    assert dmin.shape == (2, 5) and point.shape == (2, 5, 2)
    np.testing.assert_allclose(dmin, dist.min(axis=-1))
    idx = np.asarray(dist.argmin(axis=-1))
    np.testing.assert_allclose(
        point, np.take_along_axis(np.asarray(closest), idx[..., None, None], 2)[..., 0, :]
    )
    assert np.all(np.asarray(dmin) < FAR)


@pytest.mark.parametrize("layout", [np.zeros((0, 6)), np.stack([PAD, PAD])], ids=["empty", "pad"])
def test_nearest_obstacle_without_obstacles(layout: np.ndarray) -> None:
    pos = jnp.array([[[0.5, -1.0], [3.0, 2.0]]])
    obs = jnp.asarray(layout[None])
    dmin, point = _nearest(pos, obs)
    np.testing.assert_array_equal(dmin, FAR)
    np.testing.assert_array_equal(point, pos)
    grad = jax.jit(jax.grad(lambda p: _nearest(p, obs)[0].sum()))(pos)
    np.testing.assert_array_equal(grad, 0.0)


def _check_layout(layout: np.ndarray, dmin: float, start_half: float, target: np.ndarray) -> None:
    t_norm = np.linalg.norm(target)
    u = target / t_norm
    r = bounding_radius(layout)
    centres = layout[:, 1:3]
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) - r[:, None] - r[None]
    np.fill_diagonal(gaps, np.inf)
    assert np.all(gaps >= 2 * dmin)
    along = centres @ u
    assert np.all(along > start_half * np.sqrt(2) + r)
    assert np.all(along + r < t_norm)
    circles = layout[layout[:, 0] == 0]
    rects = layout[layout[:, 0] == 1]
    assert len(circles) + len(rects) == len(layout)
    assert np.all((circles[:, 3] >= 1.5) & (circles[:, 3] <= 3.0))
    assert np.all((rects[:, 3:5] >= 1.0) & (rects[:, 3:5] <= 3.0))
    assert np.all((rects[:, 5] >= 0.0) & (rects[:, 5] < np.pi))


@pytest.mark.parametrize("count", [1, 10, 20])
def test_generate_layout_constraints(count: int) -> None:
    layout = generate_layout(np.random.default_rng(count), count)
    assert layout.shape == (count, 6)
    _check_layout(layout, 2.0, 15.0, np.array([49.5, 49.5]))


def test_generate_layout_other_target_and_determinism() -> None:
    target = np.array([60.0, -10.0])
    kw = {"dmin": 1.0, "start_half": 10.0, "target": (60.0, -10.0)}
    a = generate_layout(np.random.default_rng(7), 12, **kw)
    b = generate_layout(np.random.default_rng(7), 12, **kw)
    c = generate_layout(np.random.default_rng(8), 12, **kw)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    _check_layout(a, 1.0, 10.0, target)
    assert np.any(a[:, 0] == 0) and np.any(a[:, 0] == 1)


def test_generate_layout_edge_cases() -> None:
    assert generate_layout(np.random.default_rng(0), 0).shape == (0, 6)
    with pytest.raises(ValueError, match="count"):
        generate_layout(np.random.default_rng(0), -1)
    with pytest.raises(ValueError, match="too close"):
        generate_layout(np.random.default_rng(0), 3, target=(10.0, 10.0))


def test_pad_obstacles() -> None:
    a = generate_layout(np.random.default_rng(0), 3)
    out = pad_obstacles([a, np.zeros((0, 6)), a[:1]])
    assert out.shape == (3, 3, 6)
    np.testing.assert_array_equal(out[0], a)
    np.testing.assert_array_equal(out[1], np.tile(PAD, (3, 1)))
    np.testing.assert_array_equal(out[2, 0], a[0])
    np.testing.assert_array_equal(out[2, 1:], np.tile(PAD, (2, 1)))
    assert pad_obstacles([np.zeros((0, 6))]).shape == (1, 0, 6)
    with pytest.raises(ValueError):
        pad_obstacles([np.zeros((2, 5))])
