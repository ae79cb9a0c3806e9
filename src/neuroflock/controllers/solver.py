"""Projected gradient descent on batches of independent MPC problems.

The decision variable ``x`` is an array of acceleration vectors: the axis
``vector_axis`` holds a vector's components (2 or 3) and ``problem_axes`` index the
independent problems (flocks for CMPC; flocks and agents for DMPC); every other axis
belongs to one problem's variables. After every step each vector is projected onto
the ball of radius ``amax`` (rescaled, direction kept: the plant's own bound).

The objective comes as ``value_and_grad(x) -> (f, g)`` with ``f`` the per-problem
costs (shape of ``x`` on ``problem_axes``) and ``g = d(sum f)/dx``, which is every
problem's own gradient because the problems are independent. :func:`autodiff`
builds it from a cost function with ``jax.vjp``; the MPC controllers pass their
hand-derived gradient instead (tested against :func:`autodiff`).

Step rules:

- ``fixed``: ``x <- proj(x - step * g)``;
- ``adaptive``: the authors' rule with exact gradients: a trial step is accepted if it
  lowers the problem's cost (then step x1.05) and rejected otherwise (step x0.5), so
  the accepted cost never increases;
- ``adam``: Adam's normalised step ``step * m_hat / (sqrt(v_hat) + eps)``, in
  acceleration units per iteration, so insensitive to the objective's scale
  (rho = 1e5 and cohesion ~ 1e2 share one step size).

``fixed`` and ``adam`` may shrink their step geometrically over the iterations
(``decay``).

``fixed`` and ``adam`` return the best iterate seen (per problem), so none of the
rules returns a point worse than its start.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from neuroflock.core.config import RULES
from neuroflock.core.state import Array, overflow_safe

__all__ = ["RULES", "Solution", "SolverSettings", "autodiff", "project", "solve"]

ValueAndGrad = Callable[[Array], tuple[Array, Array]]


@dataclass(frozen=True)
class SolverSettings:
    """Static solver settings (hashable: a jit static argument).

    Attributes:
      rule: step rule, one of :data:`RULES`.
      iterations: gradient iterations per solve (maximum when ``tol > 0``).
      step: initial step (adam: acceleration units per iteration; fixed and adaptive:
        acceleration units per unit of gradient).
      decay: ratio of the last iteration's step to the first (fixed and adam): the step
        shrinks geometrically, so early iterations can move far and late ones settle
        (1: constant step).
      tol: stop once no acceleration component moved more than ``tol`` in an iteration
        (0: always run ``iterations``).
      amax: radius of the acceleration ball (length / time^2).
      vector_axis: axis of ``x`` holding a vector's components.
      problem_axes: axes of ``x`` indexing independent problems.
      history: also return the accepted / best cost after every iteration.
    """

    rule: str = "adam"
    iterations: int = 50
    step: float = 0.1
    decay: float = 1.0
    tol: float = 0.0
    amax: float = 1.5
    vector_axis: int = -1
    problem_axes: tuple[int, ...] = (0,)
    history: bool = False


class Solution(NamedTuple):
    """Result of :func:`solve`.

    ``x``: the solution (shape of ``x0``); ``cost``: its per-problem cost; ``iterations``:
    iterations run (int32 scalar); ``history``: ``(iterations, *P)`` costs after every
    iteration when ``SolverSettings.history`` is set, else an empty ``(0,)`` array.
    """

    x: Array
    cost: Array
    iterations: Array
    history: Array


def project(x: Array, amax: float, axis: int = -1) -> Array:
    """Rescale every vector of ``x`` (components on ``axis``) with norm over ``amax`` to it.

    A safe square root keeps the result finite (and differentiable) at zero vectors; an
    overflowing vector comes out at length ``amax`` too
    (:func:`~neuroflock.core.state.bound_norm`).
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    over = sq > amax * amax
    out = jnp.where(over, x * (amax * jax.lax.rsqrt(jnp.where(over, sq, 1.0))), x)
    return overflow_safe(x, sq, out, amax, axis)


def autodiff(cost: Callable[[Array], Array]) -> ValueAndGrad:
    """``value_and_grad`` of a per-problem ``cost``: one forward and one backward pass.

    Pulling back a vector of ones gives the gradient of the costs' sum, which is each
    problem's own gradient when the problems are independent.
    """

    def fg(x: Array) -> tuple[Array, Array]:
        f, pullback = jax.vjp(cost, x)
        return f, pullback(jnp.ones_like(f))[0]

    return fg


def _expander(x: Array, problem_axes: tuple[int, ...]) -> Callable[[Array], Array]:
    """Broadcast a per-problem array (axes ``problem_axes`` of ``x``) against ``x``."""
    axes = {a % x.ndim for a in problem_axes}
    other = tuple(a for a in range(x.ndim) if a not in axes)
    return lambda v: jnp.expand_dims(v, other)


def solve(value_and_grad: ValueAndGrad, x0: Array, s: SolverSettings) -> Solution:
    """Minimise the per-problem costs from ``x0`` by projected gradient descent.

    Args:
      value_and_grad: ``x -> (f, g)``; ``f`` per problem, ``g`` shaped like ``x``.
      x0: starting point (projected onto the ball first).
      s: settings.
    Returns:
      A :class:`Solution`.
    """
    if s.rule not in RULES:
        raise ValueError(f"unknown step rule {s.rule!r} ({', '.join(RULES)})")
    x0 = project(x0, s.amax, s.vector_axis)
    f0, g0 = value_and_grad(x0)
    expand = _expander(x0, s.problem_axes)
    hist0 = jnp.zeros((s.iterations, *f0.shape) if s.history else (0,), f0.dtype)

    def record(hist: Array, it: Array, f: Array) -> Array:
        return jax.lax.dynamic_update_index_in_dim(hist, f, it, 0) if s.history else hist

    def cond(c: tuple) -> Array:
        return (c[-3] < s.iterations) & c[-2]

    if s.rule == "adaptive":
        # Carry: x, f, g, per-problem step, iteration, keep-going flag, history.
        init = (
            x0,
            f0,
            g0,
            jnp.full(f0.shape, s.step, x0.dtype),
            jnp.array(0),
            jnp.array(True),
            hist0,
        )

        def body(c: tuple) -> tuple:
            x, f, g, step, it, _, hist = c
            trial = project(x - expand(step) * g, s.amax, s.vector_axis)
            ft, gt = value_and_grad(trial)
            ok = ft < f
            okx = expand(ok)
            # The attempted move, accepted or not: a rejected step is not convergence.
            moved = jnp.max(jnp.abs(trial - x))
            x = jnp.where(okx, trial, x)
            g = jnp.where(okx, gt, g)
            f = jnp.where(ok, ft, f)
            step = jnp.where(ok, step * 1.05, step * 0.5)
            return x, f, g, step, it + 1, moved > s.tol, record(hist, it, f)

        x, f, _, _, it, _, hist = jax.lax.while_loop(cond, body, init)
        return Solution(x, f, it, hist)

    b1, b2, eps = 0.9, 0.999, 1e-8

    # Geometric schedule step * decay^(i / (iterations - 1)), i = 0 .. iterations - 1.
    rate = math.log(s.decay) / max(s.iterations - 1, 1)

    def update(x: Array, g: Array, m: Array, v: Array, it: Array) -> tuple[Array, Array, Array]:
        step = s.step * jnp.exp(rate * it.astype(x.dtype)) if s.decay != 1.0 else s.step
        if s.rule == "fixed":
            return project(x - step * g, s.amax, s.vector_axis), m, v
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        t = (it + 1).astype(x.dtype)
        mh = m / (1 - b1**t)
        vh = v / (1 - b2**t)
        return project(x - step * mh / (jnp.sqrt(vh) + eps), s.amax, s.vector_axis), m, v

    # Adam's moments are only carried by the adam rule (empty placeholders otherwise).
    zeros = jnp.zeros_like(x0) if s.rule == "adam" else jnp.zeros((0,), x0.dtype)
    # Carry: x, g, m, v, best x, best f, iteration, keep-going flag, history.
    init = (x0, g0, zeros, zeros, x0, f0, jnp.array(0), jnp.array(True), hist0)

    def body(c: tuple) -> tuple:
        x, g, m, v, best, fbest, it, _, hist = c
        xn, m, v = update(x, g, m, v, it)
        fn, gn = value_and_grad(xn)
        better = fn < fbest
        best = jnp.where(expand(better), xn, best)
        fbest = jnp.where(better, fn, fbest)
        moved = jnp.max(jnp.abs(xn - x))
        return xn, gn, m, v, best, fbest, it + 1, moved > s.tol, record(hist, it, fbest)

    _, _, _, _, best, fbest, it, _, hist = jax.lax.while_loop(cond, body, init)
    return Solution(best, fbest, it, hist)
