"""Projected gradient descent on batches of independent MPC problems.

The decision variable ``x`` has shape ``(*P, T, ..., d)``: ``batch_ndim`` leading
axes index independent problems (flocks for CMPC, flocks x agents for DMPC); the
last axis holds acceleration vectors, projected onto the ball of radius ``amax``
after every step. ``cost(x)`` returns the per-problem costs ``(*P)``; because the
problems are independent, the gradient of their sum is every problem's own
gradient, so one ``jax.grad`` serves the whole batch.

Step rules (chosen by closed-loop measurement, see ``benchmarks/mpc.py``):

- ``fixed``: ``x <- proj(x - step * g)``;
- ``adaptive``: the authors' rule with exact gradients: a trial step is accepted if
  it lowers the problem's cost (step x1.05) and rejected otherwise (step x0.5), so
  the accepted cost never increases;
- ``adam``: Adam's normalised step ``step * m_hat / (sqrt(v_hat) + eps)`` (in
  acceleration units, so insensitive to the objective's scale: rho = 1e5 and
  cohesion ~ 1e2 share one step size), keeping the best iterate seen.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from neuroflock.state import Array, bound_norm


@dataclass(frozen=True)
class SolverSettings:
    """Static solver settings (hashable)."""

    rule: str = "adam"
    iterations: int = 50
    step: float = 0.1
    tol: float = 0.0
    amax: float = 1.5
    batch_ndim: int = 1


def _expand(v: Array, like: Array) -> Array:
    return v.reshape(v.shape + (1,) * (like.ndim - v.ndim))


def solve(
    cost: Callable[[Array], Array], x0: Array, s: SolverSettings
) -> tuple[Array, Array, Array]:
    """Minimise ``cost`` from ``x0`` by projected gradient descent.

    Returns ``(x, cost(x), iterations_run)`` with ``cost(x)`` per problem ``(*P)``.
    """

    def per_problem(x: Array) -> tuple[Array, Array]:
        # One forward and one backward pass: the per-problem costs and, by pulling
        # back a vector of ones, the gradient of their sum (each problem's own).
        f, pullback = jax.vjp(cost, x)
        return f, pullback(jnp.ones_like(f))[0]

    x0 = bound_norm(x0, s.amax)
    f0, g0 = per_problem(x0)
    pshape = f0.shape

    if s.rule == "adaptive":
        init = (x0, f0, g0, jnp.full(pshape, s.step, x0.dtype), jnp.array(0), jnp.array(True))

        def body(c):
            x, f, g, step, it, _ = c
            trial = bound_norm(x - _expand(step, x) * g, s.amax)
            ft, gt = per_problem(trial)
            ok = ft < f
            okx = _expand(ok, x)
            moved = jnp.max(jnp.abs(jnp.where(okx, trial - x, 0.0)))
            x = jnp.where(okx, trial, x)
            g = jnp.where(okx, gt, g)
            f = jnp.where(ok, ft, f)
            step = jnp.where(ok, step * 1.05, step * 0.5)
            return x, f, g, step, it + 1, moved > s.tol

        def cond(c):
            return (c[4] < s.iterations) & c[5]

        x, f, _, _, it, _ = jax.lax.while_loop(cond, body, init)
        return x, f, it

    if s.rule == "fixed":

        def update(x, g, m, v, it):
            return bound_norm(x - s.step * g, s.amax), m, v

    elif s.rule == "adam":
        b1, b2, eps = 0.9, 0.999, 1e-8

        def update(x, g, m, v, it):
            m = b1 * m + (1 - b1) * g
            v = b2 * v + (1 - b2) * g * g
            t = (it + 1).astype(x.dtype)
            mh = m / (1 - b1**t)
            vh = v / (1 - b2**t)
            return bound_norm(x - s.step * mh / (jnp.sqrt(vh) + eps), s.amax), m, v

    else:
        raise ValueError(f"unknown step rule {s.rule!r} (fixed, adaptive, adam)")

    zeros = jnp.zeros_like(x0)
    init = (x0, g0, zeros, zeros, x0, f0, jnp.array(0), jnp.array(True))

    def body(c):
        x, g, m, v, best, fbest, it, _ = c
        xn, m, v = update(x, g, m, v, it)
        fn, gn = per_problem(xn)
        better = fn < fbest
        best = jnp.where(_expand(better, x), xn, best)
        fbest = jnp.where(better, fn, fbest)
        moved = jnp.max(jnp.abs(xn - x))
        return xn, gn, m, v, best, fbest, it + 1, moved > s.tol

    def cond(c):
        return (c[6] < s.iterations) & c[7]

    _, _, _, _, best, fbest, it, _ = jax.lax.while_loop(cond, body, init)
    return best, fbest, it
