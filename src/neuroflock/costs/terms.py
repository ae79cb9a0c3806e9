"""Cost terms of declarative flocking (paper Eqs. 5, 7, 9b and Sec. III-A).

Every term is a small pure ``jax.numpy`` function: jittable, differentiable, and
vectorised over any leading batch dimensions. Positions ``pos`` have shape
``(..., n, d)`` with ``d`` = 2 or 3, in metres; a term returns shape ``(...)`` (a
violation vector returns ``(..., m)``).

Pairs are always *unordered*: a sum "over pairs" runs over ``i < j``, so each
pair counts once (the authors' C code does the same; the paper's set ``E(p)`` in
Eq. 7 is written with ordered pairs, a factor 2 that the separation weight absorbs).

Gradients are finite everywhere, including at coincident points (zero distance),
at zero constraint violation (the exact penalty's ``sqrt(0)``) and at padding
entries (obstacle distance 1e6 gives zero violation and zero gradient). Where a
direction is undefined (two coincident points) the gradient is zero, not NaN.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from neuroflock.core.config import PENALTY_FORMS

__all__ = [
    "D2_FLOOR",
    "PENALTY_EPS",
    "PENALTY_FORMS",
    "cohesion",
    "cohesion_pairwise",
    "collision_violation",
    "control_effort",
    "obstacle_violation",
    "pair_diffs",
    "penalty",
    "penalty_slope",
    "predator_violation",
    "safe_norm",
    "separation",
    "separation_pair_term",
    "target",
]

#: Floor on a squared distance (m^2) inside ``1/|p_ij|^2``: coincident agents give
#: the finite value 1e6 (x omega = 2e9 with omega = 2000, still finite in float32).
D2_FLOOR: float = 1e-6

#: Smoothing length (m) of the ``"eps"`` penalty form.
PENALTY_EPS: float = 1e-2


def safe_norm(x: ArrayLike, axis: int = -1) -> Array:
    r"""Euclidean norm :math:`\|x\|_2` along ``axis`` with a finite gradient at zero.

    Args:
        x: array ``(..., k, ...)``; any unit.
    Returns:
        ``(...)`` without ``axis``, same unit as ``x``. At ``x = 0`` the value is 0
        and the gradient is 0 (the true norm has no gradient there; ``sqrt`` would
        give NaN).
    """
    x = jnp.asarray(x)
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0.0
    # Double `where`: the inner one keeps sqrt away from 0 so its backward pass never
    # evaluates 1/(2 sqrt(0)) * 0 = NaN in the branch that is discarded.
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def pair_diffs(pos: ArrayLike) -> Array:
    r"""Differences :math:`p_{ij} = p_i - p_j` over unordered pairs :math:`i < j`.

    Args:
        pos: positions ``(..., n, d)``, m.
    Returns:
        ``(..., n(n-1)/2, d)``, m, pairs in row-major order of ``numpy.triu_indices(n, 1)``.
    """
    pos = jnp.asarray(pos)
    n = pos.shape[-2]
    # Static (trace-time) index arrays: n is known from the shape.
    i, j = np.triu_indices(n, 1)
    return pos[..., i, :] - pos[..., j, :]


def cohesion(pos: ArrayLike) -> Array:
    r"""Cohesion term :math:`J_{cohes}` of paper Eq. 7, computed in O(n).

    .. math::
        J_{cohes}(p) = \frac{2}{n(n-1)} \sum_{i<j} \|p_{ij}\|^2
                     = \frac{2}{n-1} \sum_i \|p_i - \bar p\|^2,

    using :math:`\sum_{i<j}\|p_{ij}\|^2 = n \sum_i \|p_i - \bar p\|^2` with
    :math:`\bar p` the centroid. Pairs are unordered (:math:`i<j`).

    Args:
        pos: positions ``(..., n, d)``, m.
    Returns:
        ``(...)``, m^2 (mean squared pairwise distance). 0 when ``n < 2`` (empty sum).
    """
    pos = jnp.asarray(pos)
    n = pos.shape[-2]
    if n < 2:
        return jnp.zeros(pos.shape[:-2], dtype=pos.dtype)
    centred = pos - jnp.mean(pos, axis=-2, keepdims=True)
    return (2.0 / (n - 1)) * jnp.sum(centred * centred, axis=(-2, -1))


def cohesion_pairwise(pos: ArrayLike) -> Array:
    r"""O(n^2) reference for :func:`cohesion` (kept public for tests).

    .. math:: J_{cohes}(p) = \frac{2}{n(n-1)} \sum_{i<j} \|p_{ij}\|^2

    Args:
        pos: positions ``(..., n, d)``, m.
    Returns:
        ``(...)``, m^2. 0 when ``n < 2``.
    """
    pos = jnp.asarray(pos)
    n = pos.shape[-2]
    if n < 2:
        return jnp.zeros(pos.shape[:-2], dtype=pos.dtype)
    diff = pair_diffs(pos)
    return (2.0 / (n * (n - 1))) * jnp.sum(diff * diff, axis=(-2, -1))


def separation_pair_term(
    d2: ArrayLike, r: float, *, smooth: bool = True, eps: float = D2_FLOOR
) -> Array:
    r"""Separation contribution of pairs with squared distance ``d2``.

    .. math::
        s(d) = \begin{cases}
            \frac{1}{\max(d^2, \epsilon)} - \frac{1}{r^2} & d < r \text{ (smooth)} \\
            \frac{1}{\max(d^2, \epsilon)} & d < r \text{ (hard, paper Eq. 7)} \\
            0 & d \ge r
        \end{cases}

    The smooth form is continuous at :math:`d = r` (it tends to 0), so the optimiser
    has no reason to park pairs exactly at the cutoff (SPEC sec. 8). ``r = inf`` gives
    the uncut sum of paper Eq. 8.

    Args:
        d2: squared distances ``(...)``, m^2.
        r: cutoff radius, m.
        smooth: subtract :math:`1/r^2` so the term is continuous at ``r``.
        eps: floor on ``d2`` (m^2): coincident points give a finite value ``1/eps``
            and a zero gradient instead of inf/NaN.
    Returns:
        ``(...)``, 1/m^2.
    """
    d2 = jnp.asarray(d2)
    inv = 1.0 / jnp.maximum(d2, eps)
    if smooth:
        inv = inv - 1.0 / (r * r)
    return jnp.where(d2 < r * r, inv, 0.0)


def separation(pos: ArrayLike, r: float, *, smooth: bool = True, eps: float = D2_FLOOR) -> Array:
    r"""Separation term :math:`J_{sep}` of paper Eq. 7 over unordered pairs closer than r.

    .. math::
        J_{sep}(p) = \sum_{i<j,\ \|p_{ij}\| < r} \left(\frac{1}{\|p_{ij}\|^2}
                     - \frac{1}{r^2}\right) \quad\text{(smooth)},\qquad
        \sum_{i<j,\ \|p_{ij}\| < r} \frac{1}{\|p_{ij}\|^2} \quad\text{(hard, paper)}

    with :math:`\|p_{ij}\|^2` floored at ``eps`` (see :func:`separation_pair_term`).
    Pairs are unordered (:math:`i<j`), each counted once.

    Args:
        pos: positions ``(..., n, d)``, m.
        r: cutoff radius, m.
        smooth: continuous cutoff (default) or the paper's hard cutoff.
        eps: floor on squared distances, m^2.
    Returns:
        ``(...)``, 1/m^2.
    """
    diff = pair_diffs(pos)
    d2 = jnp.sum(diff * diff, axis=-1)
    return jnp.sum(separation_pair_term(d2, r, smooth=smooth, eps=eps), axis=-1)


def collision_violation(pos: ArrayLike, dmin: float) -> Array:
    r"""Collision-avoidance constraint violations :math:`c_{ca}(p)^+` (Sec. III-A a).

    .. math:: c_{ca,ij}^+ = \max(d_{min} - \|p_{ij}\|, 0), \quad i < j

    Args:
        pos: positions ``(..., n, d)``, m.
        dmin: minimum allowed inter-agent distance, m.
    Returns:
        ``(..., n(n-1)/2)``, m, one entry per unordered pair (order of
        :func:`pair_diffs`). Coincident points give ``dmin`` with a zero gradient.
    """
    dist = safe_norm(pair_diffs(pos), axis=-1)
    return jnp.maximum(dmin - dist, 0.0)


def obstacle_violation(obs_dist: ArrayLike, dmin: float) -> Array:
    r"""Obstacle-avoidance constraint violations :math:`c_{oa}(p, o)^+` (Sec. III-A b).

    .. math:: c_{oa,ik}^+ = \max(d_{min} - \mathrm{dist}(p_i, o_k), 0)

    Args:
        obs_dist: signed distances agent-to-obstacle ``(..., n, M)``, m, as returned by
            ``neuroflock.scenarios.obstacles.signed_distance_and_closest`` (negative
            inside; padding obstacles at 1e6 give zero violation).
        dmin: minimum allowed agent-obstacle distance, m.
    Returns:
        ``(..., n*M)``, m, flattened agent-major.
    """
    obs_dist = jnp.asarray(obs_dist)
    v = jnp.maximum(dmin - obs_dist, 0.0)
    return v.reshape((*v.shape[:-2], v.shape[-2] * v.shape[-1]))


def predator_violation(pos: ArrayLike, pred_pos: ArrayLike, dpred_min: float) -> Array:
    r"""Predator-avoidance constraint violations :math:`c_p(p, p_{pred})^+` (Sec. III-A d).

    .. math:: c_{p,ik}^+ = \max(d^{pred}_{min} - \|p_i - p^{pred}_k\|, 0)

    Args:
        pos: agent positions ``(..., n, d)``, m.
        pred_pos: predator positions ``(..., P, d)``, m.
        dpred_min: desired minimum agent-predator distance, m.
    Returns:
        ``(..., n*P)``, m, flattened agent-major.
    """
    pos = jnp.asarray(pos)
    pred_pos = jnp.asarray(pred_pos)
    dist = safe_norm(pos[..., :, None, :] - pred_pos[..., None, :, :], axis=-1)
    v = jnp.maximum(dpred_min - dist, 0.0)
    return v.reshape((*v.shape[:-2], v.shape[-2] * v.shape[-1]))


def target(pos: ArrayLike, g: ArrayLike) -> Array:
    r"""Target-seeking term :math:`J_{TS}` (Sec. III-A c).

    .. math:: J_{TS}(p) = \frac{1}{n} \sum_i \|p_i - g\|^2

    Args:
        pos: positions ``(..., n, d)``, m.
        g: target position ``(..., d)``, m.
    Returns:
        ``(...)``, m^2.
    """
    pos = jnp.asarray(pos)
    g = jnp.asarray(g)
    diff = pos - g[..., None, :]
    return jnp.mean(jnp.sum(diff * diff, axis=-1), axis=-1)


def penalty(violations: Sequence[ArrayLike], form: str) -> Array:
    r"""Combine constraint-violation vectors into one penalty (paper Eq. 9b).

    With :math:`s = \sum_k \|c_k^+\|^2` (all vectors together):

    - ``"exact"``: :math:`\sqrt{s}`, the 2-norm of the concatenated vector; this is the
      paper's :math:`\sqrt{J_{CA}^2 + J_{OA}^2}` (Eq. 10c) and :math:`J_{CA}` alone for one
      vector. Its gradient is a unit vector as soon as anything is violated and 0 at
      zero violation (finite; no NaN from :math:`\sqrt{0}`).
    - ``"smooth"``: :math:`s`, the squared violation (gradient vanishes smoothly at 0).
    - ``"eps"``: :math:`\sqrt{s + \epsilon^2} - \epsilon` with :math:`\epsilon` =
      ``PENALTY_EPS`` = 1e-2 m: equals the exact penalty up to about :math:`\epsilon`
      for violations much larger than :math:`\epsilon`, quadratic
      (:math:`s / 2\epsilon`) below it, and 0 at zero violation.

    Args:
        violations: non-empty sequence of arrays ``(..., m_k)`` (m), same or
            broadcastable leading dims; ``m_k = 0`` is allowed (contributes 0).
        form: one of ``PENALTY_FORMS``.
    Returns:
        ``(...)``: m for "exact"/"eps", m^2 for "smooth".
    Raises:
        ValueError: unknown ``form`` or empty ``violations``.
    """
    if form not in PENALTY_FORMS:
        raise ValueError(f"unknown penalty form {form!r}; valid forms: {', '.join(PENALTY_FORMS)}")
    if len(violations) == 0:
        raise ValueError("penalty needs at least one violation vector")
    # Sum squares per vector then add: same value as the norm of the concatenation,
    # without requiring equal leading shapes.
    s = sum(jnp.sum(jnp.square(jnp.asarray(v)), axis=-1) for v in violations)
    return penalty_slope(s, form)[0]


def penalty_slope(s: ArrayLike, form: str) -> tuple[Array, Array]:
    """Penalty ``P(s)`` of summed squared violations ``s (...)`` and its slope ``dP/ds``.

    The one implementation of the forms of :func:`penalty` (which differentiates its
    value with ``jax.grad``; the MPC's hand gradients use the slope). The exact form's
    slope is 0 at ``s = 0`` (where ``ds`` is 0 too), so gradients are finite everywhere;
    a double ``where`` keeps ``sqrt`` away from 0 in the discarded branch.
    """
    s = jnp.asarray(s)
    if form == "smooth":
        return s, jnp.ones_like(s)
    if form == "eps":
        root = jnp.sqrt(s + PENALTY_EPS * PENALTY_EPS)
        return root - PENALTY_EPS, 0.5 / root
    pos = s > 0.0
    root = jnp.sqrt(jnp.where(pos, s, 1.0))
    return jnp.where(pos, root, 0.0), jnp.where(pos, 0.5 / root, 0.0)


def control_effort(acc: ArrayLike) -> Array:
    r"""Control-effort sum of paper Eq. 5 (without the weight :math:`\lambda`).

    .. math:: E(a) = \sum_{t=0}^{T-1} \sum_i \|a_i(k+t \mid k)\|^2

    Args:
        acc: accelerations ``(..., T, n, d)``, m/s^2.
    Returns:
        ``(...)``, m^2/s^4.
    """
    acc = jnp.asarray(acc)
    return jnp.sum(acc * acc, axis=(-3, -2, -1))
