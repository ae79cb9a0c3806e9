"""The distributed neural controllers' networks (flax nnx), paper Sec. III-B and IV.

Architectures (:func:`paper_spec`, :func:`set_spec`):

- **DNN** (2D scenarios): 5 hidden layers x 64 units, sigmoid, linear head of d = 2.
- **3D DNN** (paper Sec. V-A): 5 hidden layers x 84 units, ReLU, linear head of d = 3.
- **LSTM**: 2 stacked layers x 34 cells and a linear head applied to the last layer's
  output at every step. Keras ``LSTM(activation="sigmoid")`` semantics: the gates
  (input, forget, output) are sigmoid as always, and sigmoid replaces tanh for the
  candidate ``g`` and the output squashing ``h = o * sigmoid(c)``.

Parameter counts (:func:`neuroflock.learning.modelio.param_count`, tested): the DNN has
``64 F + 16,834`` parameters with 2 outputs, so 24 features give 18,370, the paper's
figure exactly; the 3D DNN with 36 features and 3 outputs has 31,923, exactly the
paper's. The paper's other counts do not fit its own feature sizes and are *not*
reproduced by padding inputs: its obstacle DNN count 19,138 fits 36 inputs, not the
38 it states; its predator DNN count 19,266 fits 38 inputs, not 28; and no 2 x 34
LSTM with a 2-unit head gives its 18,644 (a Keras one with 24 inputs has 17,478; the
paper's LSTM counts 20,324 and 20,604 fit no input size of a 2 x 34 Keras LSTM with a
2-unit head either, since those counts step by 136 per input feature from 17,478).

Beyond the paper, **set** (:class:`SetNet`, issue #27): DeepSets over the agent's
neighbourhood tokens (:mod:`neuroflock.learning.tokens`): ``phi`` (one layer of 64
ReLU) maps every token, a masked mean and a masked max pool them, and ``rho`` (2 x 64 ReLU) plus a
linear head map the two pools and the context (own velocity, token count, world
features) to the acceleration. Permutation invariant in the tokens; padding tokens
(mask 0) take no part. 13,058 parameters in 2D basic (K = 16). ``phi_inputs = "geo"``
gives phi each token's distance, inverse-distance vector and radial speed as well
(:func:`geo_inputs`) and rho a third pool, the sum / K.

Initialisation follows Keras (the authors' framework): Glorot-uniform kernels, zero
biases, orthogonal recurrent kernels and a forget-gate bias of 1.

Modules are used for construction and by name; every computation outside this file
goes through the pure functions :func:`apply_dnn`, :func:`lstm_step` and
:func:`apply_lstm`, which merge a cached graph definition with a params pytree (a plain
nested dict of arrays) so they can run under ``jax.jit`` with the params as data.
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from neuroflock.core.state import Array
from neuroflock.learning.modelio import GEO_EPS, ModelSpec, check_tensors, param_count

__all__ = [
    "DNN",
    "LSTM",
    "ModelSpec",
    "Params",
    "SetNet",
    "apply_dnn",
    "apply_lstm",
    "build",
    "from_tensors",
    "init_params",
    "lstm_step",
    "paper_spec",
    "param_count",
    "set_spec",
    "to_tensors",
]

Params = Any
"""A model's trainable arrays as a nested dict (``nnx.to_pure_dict`` of its state)."""

FUSED_ROWS = 4096
"""Above this many agents in one call, :class:`SetNet` pools its tokens one by one
(:meth:`SetNet._pools_fused`); at or below, over phi's stored output (training)."""

_ACT = {"sigmoid": jax.nn.sigmoid, "relu": jax.nn.relu, "tanh": jnp.tanh}
_NONNEGATIVE = ("sigmoid", "relu")
"""Activations with no negative value: a masked max pool of theirs may read the padding
tokens as 0 (it changes no max over one or more tokens in view, and is the pool's 0 when
none is), so the sum and the max read one masked array."""


def paper_spec(
    arch: str,
    inputs: int,
    outputs: int,
    *,
    hidden: int | None = None,
    layers: int | None = None,
    activation: str | None = None,
    window: int = 16,
) -> ModelSpec:
    """The paper's architecture for ``arch`` (``dnn`` or ``lstm``), fields overridable.

    ``dnn`` picks 5 x 64 sigmoid in 2D (``outputs == 2``) and 5 x 84 ReLU in 3D
    (``outputs == 3``, paper Sec. V-A). ``lstm`` is 2 x 34 with a sigmoid cell
    activation, trained on windows of ``window`` control steps. ``set`` (not the
    paper's) is :func:`set_spec` with no tokens (which its checks refuse).
    """
    if arch == "set":
        return set_spec(inputs, outputs, hidden=hidden, layers=layers, activation=activation)
    if arch == "dnn":
        h, n, act = (84, 5, "relu") if outputs == 3 else (64, 5, "sigmoid")
        window = 0
    elif arch == "lstm":
        h, n, act = 34, 2, "sigmoid"
    else:
        raise ValueError(f"unknown arch {arch!r} (known: dnn, lstm, set)")
    return ModelSpec(
        arch=arch,
        inputs=inputs,
        outputs=outputs,
        hidden=hidden or h,
        layers=layers or n,
        activation=activation or act,
        window=window,
    )


def set_spec(
    inputs: int,
    outputs: int,
    *,
    tokens: int = 0,
    phi_inputs: str = "pv",
    hazard_tokens: int = 0,
    hidden: int | None = None,
    layers: int | None = None,
    activation: str | None = None,
) -> ModelSpec:
    """The ``set`` architecture (not the paper's): phi (1 x 64) and rho (2 x 64) ReLU
    over ``tokens`` neighbour tokens and ``hazard_tokens`` world tokens, phi seeing
    ``phi_inputs`` of each; ``hidden``, ``layers``, ``activation`` override."""
    return ModelSpec(
        arch="set",
        inputs=inputs,
        outputs=outputs,
        hidden=hidden or 64,
        layers=layers or 2,
        activation=activation or "relu",
        tokens=tokens,
        phi_inputs=phi_inputs,
        hazard_tokens=hazard_tokens,
    )


def _dense(fan_in: int, fan_out: int, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(
        fan_in,
        fan_out,
        kernel_init=nnx.initializers.glorot_uniform(),
        bias_init=nnx.initializers.zeros_init(),
        rngs=rngs,
    )


class DNN(nnx.Module):
    """Dense network ``(..., F) -> (..., d)``: ``layers`` x ``hidden`` + linear head."""

    def __init__(self, spec: ModelSpec, *, rngs: nnx.Rngs):
        sizes = [spec.inputs] + [spec.hidden] * spec.layers
        self.hidden = nnx.List([_dense(a, b, rngs) for a, b in itertools.pairwise(sizes)])
        self.head = _dense(spec.hidden, spec.outputs, rngs)
        self.activation = spec.activation

    def __call__(self, x: Array) -> Array:
        act = _ACT[self.activation]
        for layer in self.hidden:
            x = act(layer(x))
        return self.head(x)


class SetNet(nnx.Module):
    """DeepSets over neighbourhood tokens ``(..., K (1 + 2 d) + C) -> (..., d)``.

    The flat input is unflattened into ``K`` tokens ``[mask, p, v]`` and the context;
    ``phi`` acts on every token's ``[p, v]``, the pools are the mean and the max of
    ``phi`` over the tokens whose mask is 1 (both 0 when none is), and ``rho`` maps
    ``[mean, max, context]``. The mask enters only as a gate, so a padding token's
    values take no part in any arithmetic that reaches the output.
    """

    def __init__(self, spec: ModelSpec, *, rngs: nnx.Rngs):
        h = spec.hidden
        rho_in = [spec.rho_inputs] + [h] * spec.layers
        # One layer: phi runs on every token (K per agent), so its cost is K times rho's;
        # a second 64 x 64 layer made a training step 3x dearer (benchmarks/set.py).
        self.phi = nnx.List([_dense(spec.phi_width, h, rngs)])
        # The world's tokens (obstacle parts) are another kind of thing: their own phi.
        self.psi = nnx.List([_dense(spec.phi_width, h, rngs)] if spec.hazard_tokens else [])
        self.rho = nnx.List([_dense(a, b, rngs) for a, b in itertools.pairwise(rho_in)])
        self.head = _dense(h, spec.outputs, rngs)
        self.activation = spec.activation
        self.tokens = spec.tokens
        self.hazards = spec.hazard_tokens
        self.token_size = spec.token_size
        self.geo = spec.phi_inputs == "geo"

    def __call__(self, x: Array) -> Array:
        k, t = self.tokens, self.token_size
        rows = math.prod(x.shape[:-1])
        pools = self._pools_fused if rows > FUSED_ROWS else self._pools_stored
        groups = [(0, k, self.phi)] + ([(k, self.hazards, self.psi)] if self.hazards else [])
        parts = []
        for first, count, layers in groups:
            mean, top, seen = pools(x, first, count, layers)
            parts += [mean, top]
            if self.geo:  # the sum / K as well (the cohesion term is a sum)
                parts.append(mean * seen / count)
        y = jnp.concatenate([*parts, x[..., (k + self.hazards) * t :]], axis=-1)
        act = _ACT[self.activation]
        for layer in self.rho:
            y = act(layer(y))
        return self.head(y)

    def _pools_stored(
        self, x: Array, first: int, k: int, layers: Any
    ) -> tuple[Array, Array, Array]:
        """The masked mean and max over ``layers`` (phi, psi) of tokens ``first`` ..
        ``first + k - 1``, and the count of them in view, phi stored ``(..., k, h)``."""
        act = _ACT[self.activation]
        t = self.token_size
        tok = x[..., first * t : (first + k) * t].reshape(*x.shape[:-1], k, t)
        seen = tok[..., :1] > 0.5  # (..., k, 1)
        z = geo_inputs(tok[..., 1:], jnp) if self.geo else tok[..., 1:]
        for layer in layers:
            z = act(layer(z))
        count = jnp.sum(seen, axis=-2).astype(z.dtype)  # (..., 1)
        # where, not a product: a padding token's phi must not reach the sum even as 0 * x.
        zs = jnp.where(seen, z, 0.0)
        total = jnp.sum(zs, axis=-2)
        if self.activation in _NONNEGATIVE:
            # One masked array for both pools (at 30 agents a (30, K, h) array less).
            top = jnp.max(zs, axis=-2)
        else:
            top = jnp.where(count > 0, jnp.max(jnp.where(seen, z, -jnp.inf), axis=-2), 0.0)
        return total / jnp.maximum(count, 1.0), top, count

    def _pools_fused(self, x: Array, first: int, k: int, layers: Any) -> tuple[Array, Array, Array]:
        """The same pools token by token: a running sum, max and count.

        XLA fuses the loop into one pass that never stores phi's ``(..., K, h)``:
        at 10,000 agents on one CPU thread, storing it cost more than computing it
        (the step 187 ms against 68 ms; benchmarks/set.py), and phi's first layer,
        a dense layer on a 4-wide token, ran far below the matmul rate, so it is
        written as a sum over its few input columns. Its gradient costs 2.6x the
        stored form's in a training step of 500 samples, hence two forms.
        """
        act = _ACT[self.activation]
        t = self.token_size
        total = top = count = jnp.zeros(())
        for j in range(first, first + k):
            tok = x[..., j * t : (j + 1) * t]
            seen = tok[..., :1] > 0.5  # (..., 1)
            # Column by column: a concatenated geo input is stored, not fused (14x slower
            # pools at 10,000 agents, benchmarks/set.py).
            cols = geo_columns(tok[..., 1:], jnp) if self.geo else _columns(tok[..., 1:])
            z = act(_narrow_dense(layers[0], cols))
            for layer in layers[1:]:
                z = act(layer(z))
            zs = jnp.where(seen, z, 0.0)
            zm = zs if self.activation in _NONNEGATIVE else jnp.where(seen, z, -jnp.inf)
            if j == first:
                total, top, count = zs, zm, seen.astype(z.dtype)
            else:
                total, top, count = total + zs, jnp.maximum(top, zm), count + seen
        if self.activation not in _NONNEGATIVE:
            top = jnp.where(count > 0, top, 0.0)
        return total / jnp.maximum(count, 1.0), top, count


def geo_inputs(z: Any, xp: Any) -> Any:
    """phi's ``geo`` input of normalised tokens ``z (..., 2 d)`` = ``[p, v]``:
    ``[p, v, r, p / r^2, (p . v) / r]`` with ``r^2 = |p|^2 + GEO_EPS``, ``(..., 3 d + 2)``.

    The separation cost's gradient is a sum of inverse-distance vectors and a collision
    is foretold by the closing speed; one ReLU layer of ``[p, v]`` can only approximate
    either piecewise linearly (the ``pv`` set model underfits near hazards, issue #27).
    ``xp`` is ``jax.numpy`` or ``numpy`` (the NumPy reference computes the same).
    """
    return xp.concatenate(geo_columns(z, xp), axis=-1)


def _columns(z: Array) -> list[Array]:
    return [z[..., i : i + 1] for i in range(z.shape[-1])]


def geo_columns(z: Any, xp: Any) -> list[Any]:
    """:func:`geo_inputs` as its ``3 d + 2`` columns ``(..., 1)``, in order."""
    d = z.shape[-1] // 2
    p, v = _columns(z[..., :d]), _columns(z[..., d:])
    r2 = sum(c * c for c in p) + GEO_EPS
    r = xp.sqrt(r2)
    radial = sum(a * b for a, b in zip(p, v, strict=True)) / r
    return [*p, *v, r, *(c / r2 for c in p), radial]


def _narrow_dense(layer: nnx.Linear, cols: list[Array]) -> Array:
    """``layer(z)`` for a narrow input given as its columns ``(..., 1)``: bias plus one
    broadcast product per column (elementwise, fused by XLA; the same sums as the
    matmul, in column order)."""
    w, out = layer.kernel[...], layer.bias[...]
    for i, c in enumerate(cols):
        out = out + c * w[i]
    return out


class KerasLSTMCell(nnx.Module):
    """One LSTM layer's cell with Keras's fused layout (gate columns i, f, g, o)."""

    def __init__(self, fan_in: int, hidden: int, activation: str, *, rngs: nnx.Rngs):
        glorot = nnx.initializers.glorot_uniform()
        ortho = nnx.initializers.orthogonal()
        self.kernel = nnx.Param(glorot(rngs.params(), (fan_in, 4 * hidden), jnp.float32))
        # Orthogonal per gate block, as Keras initialises the (h, 4h) recurrent kernel.
        blocks = [ortho(rngs.params(), (hidden, hidden), jnp.float32) for _ in range(4)]
        self.recurrent_kernel = nnx.Param(jnp.concatenate(blocks, axis=1))
        bias = jnp.zeros((4 * hidden,), jnp.float32).at[hidden : 2 * hidden].set(1.0)
        self.bias = nnx.Param(bias)  # unit forget bias (Keras default)
        self.activation = activation

    def __call__(self, x: Array, h: Array, c: Array) -> tuple[Array, Array]:
        """``x (..., fan_in)``, ``h``, ``c (..., hidden)`` -> new ``(h, c)``."""
        act = _ACT[self.activation]
        z = x @ self.kernel[...] + h @ self.recurrent_kernel[...] + self.bias[...]
        i, f, g, o = jnp.split(z, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * act(g)
        h = jax.nn.sigmoid(o) * act(c)
        return h, c


class LSTM(nnx.Module):
    """Stacked LSTM + linear head; :meth:`step` is one control step, ``__call__`` a window."""

    def __init__(self, spec: ModelSpec, *, rngs: nnx.Rngs):
        self.cells = nnx.List(
            [
                KerasLSTMCell(
                    spec.inputs if i == 0 else spec.hidden, spec.hidden, spec.activation, rngs=rngs
                )
                for i in range(spec.layers)
            ]
        )
        self.head = _dense(spec.hidden, spec.outputs, rngs)

    def step(self, x: Array, h: Array, c: Array) -> tuple[Array, Array, Array]:
        """One control step: ``x (..., F)``, ``h``, ``c (..., layers, hidden)``.

        Returns the output ``(..., d)`` and the new ``(h, c)``.
        """
        hs, cs = [], []
        for i, cell in enumerate(self.cells):
            hi, ci = cell(x, h[..., i, :], c[..., i, :])
            hs.append(hi)
            cs.append(ci)
            x = hi
        return self.head(x), jnp.stack(hs, axis=-2), jnp.stack(cs, axis=-2)

    def __call__(self, xs: Array) -> Array:
        """A window from the zero state: ``xs (..., W, F)`` -> outputs ``(..., W, d)``."""
        lead = xs.shape[:-2]
        shape = (*lead, len(self.cells), self.head.in_features)
        zeros = jnp.zeros(shape, xs.dtype)

        def body(carry, x):
            y, h, c = self.step(x, *carry)
            return (h, c), y

        _, ys = jax.lax.scan(body, (zeros, zeros), jnp.moveaxis(xs, -2, 0))
        return jnp.moveaxis(ys, 0, -2)


def build(spec: ModelSpec, seed: int = 0) -> DNN | LSTM | SetNet:
    """A freshly initialised module for ``spec`` (seeded)."""
    rngs = nnx.Rngs(params=seed)
    return {"dnn": DNN, "lstm": LSTM, "set": SetNet}[spec.arch](spec, rngs=rngs)


@functools.lru_cache(maxsize=64)
def _graphdef(spec: ModelSpec) -> Any:
    # Shapes only (no initialisation work): the graph definition is all merge needs.
    abstract = nnx.eval_shape(lambda: build(spec))
    return nnx.split(abstract)[0]


def init_params(spec: ModelSpec, seed: int = 0) -> Params:
    """Initial trainable arrays of ``spec`` as a nested dict."""
    return nnx.to_pure_dict(nnx.state(build(spec, seed), nnx.Param))


def _module(spec: ModelSpec, params: Params) -> Any:
    return nnx.merge(_graphdef(spec), params)


def apply_dnn(spec: ModelSpec, params: Params, x: Array) -> Array:
    """Feed-forward pass (DNN or set) on normalised features ``x (..., F)`` -> ``(..., d)``."""
    return _module(spec, params)(x)


def lstm_step(
    spec: ModelSpec, params: Params, x: Array, h: Array, c: Array
) -> tuple[Array, Array, Array]:
    """One LSTM control step; see :meth:`LSTM.step`."""
    return _module(spec, params).step(x, h, c)


def apply_lstm(spec: ModelSpec, params: Params, xs: Array) -> Array:
    """LSTM over windows ``xs (..., W, F)`` from the zero state -> ``(..., W, d)``."""
    return _module(spec, params)(xs)


def apply(spec: ModelSpec, params: Params, x: Array) -> Array:
    """The training forward pass: :func:`apply_dnn` or :func:`apply_lstm` by ``spec``."""
    return apply_lstm(spec, params, x) if spec.arch == "lstm" else apply_dnn(spec, params, x)


def to_tensors(params: Params) -> dict[str, np.ndarray]:
    """Flat ``name -> float32 array`` (``hidden.0.kernel``) of a params dict."""
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    out = {}
    for path, leaf in flat:
        name = ".".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)
        out[name] = np.asarray(leaf, np.float32)
    return out


def from_tensors(spec: ModelSpec, tensors: dict[str, np.ndarray]) -> Params:
    """The params dict of ``spec`` filled from flat tensors (names and shapes checked)."""

    check_tensors(spec, tensors)
    return params_from_tensors(lambda: build(spec), tensors)


def params_from_tensors(make: Any, tensors: dict[str, Any]) -> Params:
    """The params dict of the module ``make()`` builds (shapes only, nothing run), each
    leaf taken from ``tensors`` by its dotted path (``rho.0.kernel``); the caller has
    checked the names and shapes."""
    template = nnx.to_pure_dict(nnx.state(nnx.eval_shape(make), nnx.Param))

    def fill(path: tuple, leaf: Any) -> Array:
        name = ".".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)
        return jnp.asarray(tensors[name], jnp.float32)

    return jax.tree_util.tree_map_with_path(fill, template)
