"""The compiled work of training: one jitted epoch of Adam steps over minibatches, and
the validation loss of fixed samples.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from neuroflock.core.errors import ConfigError
from neuroflock.learning import models
from neuroflock.learning.modelio import ModelSpec


def windows(k: int, w: int) -> tuple[int, int]:
    """(windows per sequence J, number of grid offsets) for sequences of k steps."""
    if w > k:
        raise ConfigError(f"LSTM window {w} is longer than the runs' {k} control steps")
    j = max(1, (k - w + 1) // w)
    return j, min(w, k - j * w + 1)


def _loss(
    spec: ModelSpec, params: Any, x: jax.Array, y: jax.Array, w: jax.Array | None = None
) -> jax.Array:
    """Mean squared error; with sample weights ``w`` (``y``'s shape less its last axis)
    the weighted mean over samples (a minibatch of weights 1 gives the plain mean)."""
    err = (models.apply(spec, params, x) - y) ** 2
    if w is None:
        return jnp.mean(err)
    return jnp.sum(jnp.mean(err, axis=-1) * w) / jnp.sum(w)


@dataclass(frozen=True)
class Adam:
    """Adam's settings (hashable, so compiled epochs are shared by equal settings).

    ``decay_steps > 0``: cosine decay of the lr over that many steps to 1% of ``lr``.
    """

    lr: float
    b1: float
    b2: float
    eps: float
    decay_steps: int = 0

    def transform(self) -> optax.GradientTransformation:
        lr: Any = self.lr
        if self.decay_steps:
            lr = optax.cosine_decay_schedule(self.lr, self.decay_steps, alpha=0.01)
        return optax.adam(lr, b1=self.b1, b2=self.b2, eps=self.eps)


def _minibatches(key: jax.Array, total: int, batch: int, steps: int) -> jax.Array:
    """Sample indices ``(steps, b)`` into ``total`` units, ``b = min(batch, total)``.

    ``steps`` 0: one pass (a permutation: ``total // b`` minibatches, the remainder left
    out). ``steps`` minibatches that fit in the data: drawn uniformly with replacement,
    at a cost independent of ``total`` (a permutation of DAgger's aggregate, millions of
    samples, took longer than the steps themselves: 13 s for 8.4 M samples on one core).
    More than the data hold: whole permutations, concatenated.
    """
    b = min(batch, total)
    if not steps:
        return jax.random.permutation(key, total)[: (total // b) * b].reshape(-1, b)
    if steps * b <= total:
        return jax.random.randint(key, (steps, b), 0, total)
    passes = -(-steps * b // total)
    perms = [jax.random.permutation(k, total) for k in jax.random.split(key, passes)]
    return jnp.concatenate(perms)[: steps * b].reshape(steps, b)


@functools.lru_cache(maxsize=32)
def make_epoch(
    spec: ModelSpec, opt: Adam, batch: int, sequence_len: int = 0, steps: int = 0
) -> Callable:
    """The jitted epoch ``(params, opt_state, key, X, Y, W) -> (params, opt_state, loss)``.

    DNN: ``X (S, F)``, ``Y (S, d)``, sample weights ``W (S,)``. LSTM: ``X (N, K, F)``,
    ``Y (N, K, d)``, ``W (N, K)`` sequences of ``sequence_len`` steps, windows drawn
    inside; ``W`` None: unweighted. ``steps``: optimiser steps per epoch (0: one pass
    over the data, see :func:`_minibatches`). ``loss`` is the mean minibatch loss of the
    epoch. Cached: fits with equal settings reuse the compiled epoch.
    """
    tx = opt.transform()
    grad = jax.value_and_grad(lambda p, x, y, w: _loss(spec, p, x, y, w))

    def update(carry, xyw):
        p, o = carry
        loss, g = grad(p, *xyw)
        upd, o = tx.update(g, o, p)
        return (optax.apply_updates(p, upd), o), loss

    if spec.arch != "lstm":

        def epoch(params, opt_state, key, X, Y, W=None):
            perm = _minibatches(key, X.shape[0], batch, steps)

            def body(c, idx):
                return update(c, (X[idx], Y[idx], None if W is None else W[idx]))

            (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), perm)
            return params, opt_state, jnp.mean(losses)

    else:
        w = spec.window
        j, offsets = windows(sequence_len, w)

        def epoch(params, opt_state, key, X, Y, W=None):
            k_off, k_perm = jax.random.split(key)
            offset = jax.random.randint(k_off, (), 0, offsets)
            perm = _minibatches(k_perm, X.shape[0] * j, batch, steps)

            def body(c, ids):
                seq = ids // j
                t = (offset + (ids % j) * w)[:, None] + jnp.arange(w)[None, :]
                at = (seq[:, None], t)
                return update(c, (X[at], Y[at], None if W is None else W[at]))

            (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), perm)
            return params, opt_state, jnp.mean(losses)

    return jax.jit(epoch)


@functools.lru_cache(maxsize=32)
def make_eval(spec: ModelSpec) -> Callable:
    """Jitted per-component squared-error sums over chunked samples.

    ``(params, X (C, chunk, ...), Y (C, chunk, ..., d), mask (C, chunk)) -> (d,)``.
    """

    def run(params, X, Y, mask):
        def one(args):
            x, y, m = args
            e = (models.apply(spec, params, x) - y) ** 2
            e = e.reshape(e.shape[0], -1, e.shape[-1]).sum(axis=1)
            return jnp.sum(e * m[:, None], axis=0)

        return jax.lax.map(one, (X, Y, mask)).sum(axis=0)

    return jax.jit(run)


@functools.lru_cache(maxsize=32)
def stateful(spec: ModelSpec) -> Callable:
    """Jitted LSTM over whole sequences ``(N, K, F)`` from the zero state."""
    return jax.jit(lambda p, x: models.apply_lstm(spec, p, x))


def val_subset(total: int, cap: int, seed: int) -> np.ndarray | slice:
    """Sorted seeded choice of ``cap`` of ``total`` validation rows (all if cap is 0)."""
    if not cap or cap >= total:
        return slice(None)
    return np.sort(np.random.default_rng([seed, 3]).choice(total, cap, replace=False))


def _chunked(x: np.ndarray, chunk: int) -> np.ndarray:
    c = max(1, math.ceil(x.shape[0] / chunk))
    size = min(chunk, x.shape[0])
    pad = c * size - x.shape[0]
    x = np.concatenate([x, np.zeros((pad, *x.shape[1:]), x.dtype)]) if pad else x
    return x.reshape(c, size, *x.shape[1:])


class Evaluator:
    """Validation MSE per output component (normalised units) of fixed samples."""

    def __init__(self, spec: ModelSpec, x: np.ndarray, y: np.ndarray, chunk: int):
        self.fn = make_eval(spec)
        self.count = x.shape[0] * (x.shape[1] if spec.arch == "lstm" else 1)
        self.X = jnp.asarray(_chunked(x, chunk))
        self.Y = jnp.asarray(_chunked(y, chunk))
        self.M = jnp.asarray(_chunked(np.ones(x.shape[0], np.float32), chunk))

    def __call__(self, params: Any) -> np.ndarray:
        return np.asarray(self.fn(params, self.X, self.Y, self.M), np.float64) / self.count
