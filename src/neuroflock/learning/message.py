"""Learned message passing over the sensing graph (issue #41), beyond the paper.

Every agent i senses the neighbour tokens of the ``set`` controller
(:mod:`neuroflock.learning.tokens`: its K nearest, those within the radius or among
the :data:`~neuroflock.learning.tokens.TOKEN_FLOOR` nearest in view). Per control step:

1. **Encode.** ``phi`` maps every token in view (as :class:`~neuroflock.learning.models.SetNet`),
   a masked mean and max pool them (and the sum / K for ``geo``; the world tokens by
   their own ``psi``), and ``enc`` maps ``[pools, context, c_i]`` to ``h_i`` (width
   ``hidden``), ``c_i`` the agent's carried message state (zeros without a carry).
2. **M rounds** (one exchange each, the same weights every round): agent j sends
   ``m_j = W_m h_j`` (width ``width``) to every agent that senses it; agent i maps each
   received message with what it senses of the sender, ``e_ij = act(A [m_j, phi_ij])``
   (``phi_ij``: the sender's token after ``phi``), pools the ``e_ij`` of its tokens in
   view (masked mean and max) and updates ``h_i <- h_i + act(U [h_i, mean, max])``.
3. **Decode.** ``rho`` (``layers`` x ``hidden``) and a linear head map ``h_i`` to the
   (normalised) acceleration; with a carry, ``c_i <- tanh(W_c h_i)`` (width ``width``)
   is kept for the next control step.

Locality: ``h_i`` after encoding depends on agent i's view (one hop of the sensing
graph: i senses j) and ``c_i``; each round adds one hop, so the output depends only
on the agents within ``M + 1`` sensing hops of i in this step (one of sensing, M of
messages) and on the carried states of those within M hops. Permutation invariant:
every agent applies the same functions and pools over its neighbours. Padding tokens
(mask 0: beyond the radius, beyond the flock) enter only through ``jnp.where`` gates.

Bytes per agent per control step: ``4 width M`` (float32), broadcast to the agents
that sense it.

Arrays are batch first: features ``(B, n, F)`` in the set layout, the sensing graph's
neighbour indices ``idx (B, n, k)`` (``k = min(K, n - 1)``, nearest first, the kNN of
:func:`neuroflock.spatial.neighbors.knn` that built the tokens), carry ``(B, n, width)``.
"""

from __future__ import annotations

import functools
import itertools
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from neuroflock.core.state import Array
from neuroflock.learning.models import _ACT, _dense, geo_inputs, params_from_tensors
from neuroflock.learning.modelspec import MessageSpec, check_tensors
from neuroflock.spatial.neighbors import gather


class MessageNet(nnx.Module):
    """The network of the module docstring; :meth:`__call__` is one control step."""

    def __init__(self, spec: MessageSpec, *, rngs: nnx.Rngs):
        h, w = spec.hidden, spec.width
        groups = 1 + (spec.hazard_tokens > 0)
        enc_in = groups * spec.pools * h + spec.context + (w if spec.carry else 0)
        self.phi = _dense(spec.phi_width, h, rngs)
        self.psi = nnx.List([_dense(spec.phi_width, h, rngs)] if spec.hazard_tokens else [])
        self.enc = _dense(enc_in, h, rngs)
        self.send = _dense(h, w, rngs)
        self.edge = _dense(w + h, h, rngs)
        self.update = _dense(3 * h, h, rngs)
        rho = [h] * (spec.layers + 1)
        self.rho = nnx.List([_dense(a, b, rngs) for a, b in itertools.pairwise(rho)])
        self.head = _dense(h, spec.outputs, rngs)
        self.keep = nnx.List([_dense(h, w, rngs)] if spec.carry else [])
        self.spec = spec

    def _tokens(self, x: Array, first: int, count: int, layer: Any) -> tuple[Array, Array]:
        """phi of tokens ``first .. first + count - 1``: ``(..., count, h)`` and their
        in-view gate ``(..., count, 1)``."""
        s = self.spec
        t = s.token_size
        tok = x[..., first * t : (first + count) * t].reshape(*x.shape[:-1], count, t)
        seen = tok[..., :1] > 0.5
        z = geo_inputs(tok[..., 1:], jnp) if s.phi_inputs == "geo" else tok[..., 1:]
        return _ACT[s.activation](layer(z)), seen

    def __call__(
        self, x: Array, idx: Array, carry: Array | None, links: Array | None = None
    ) -> tuple[Array, Array | None]:
        """``x (B, n, F)`` normalised features, ``idx (B, n, k)``, ``carry (B, n, W)``
        or None -> ``(B, n, d)`` normalised accelerations and the new carry.
        ``links (M, B, n, k)`` bool, or None (all): whether agent i receives the message
        of its neighbour in slot j in round r; a lost message leaves the pools as if
        that neighbour had sent nothing (its token is still sensed)."""
        s = self.spec
        act = _ACT[s.activation]
        k = idx.shape[-1]
        z, seen = self._tokens(x, 0, s.tokens, self.phi)
        groups = [(z, seen, s.tokens)]
        if s.hazard_tokens:
            z_h, seen_h = self._tokens(x, s.tokens, s.hazard_tokens, self.psi[0])
            groups.append((z_h, seen_h, s.hazard_tokens))
        parts = []
        for zg, sg, count in groups:
            mean, top = _pool(zg, sg)
            parts += [mean, top]
            if s.phi_inputs == "geo":
                parts.append(mean * jnp.sum(sg, axis=-2) / count)
        parts.append(x[..., (s.tokens + s.hazard_tokens) * s.token_size :])
        if s.carry:
            parts.append(carry)
        hid = act(self.enc(jnp.concatenate(parts, axis=-1)))
        # Messages travel only along the kNN slots the tokens came from (the first k).
        z_k, seen_k = z[..., :k, :], seen[..., :k, :]
        for r in range(s.rounds):
            msg = gather(self.send(hid), idx)  # (B, n, k, W): what each sensed agent sent
            e = act(self.edge(jnp.concatenate([msg, z_k], axis=-1)))
            got = seen_k if links is None else seen_k & links[r][..., None]
            mean, top = _pool(e, got)
            hid = hid + act(self.update(jnp.concatenate([hid, mean, top], axis=-1)))
        y = hid
        for layer in self.rho:
            y = act(layer(y))
        new = jnp.tanh(self.keep[0](hid)) if s.carry else None
        return self.head(y), new


def _pool(z: Array, seen: Array) -> tuple[Array, Array]:
    """Masked mean and max over axis -2 of ``z (..., k, h)`` (ReLU outputs >= 0, so a
    0 in place of an unseen token changes no max; both 0 when none is seen)."""
    zs = jnp.where(seen, z, 0.0)
    count = jnp.maximum(jnp.sum(seen, axis=-2).astype(z.dtype), 1.0)
    return jnp.sum(zs, axis=-2) / count, jnp.max(zs, axis=-2)


def build(spec: MessageSpec, seed: int = 0) -> MessageNet:
    """A freshly initialised network (seeded)."""
    if spec.activation != "relu":
        raise ValueError("the message model's pools assume ReLU (non-negative) activations")
    return MessageNet(spec, rngs=nnx.Rngs(params=seed))


def init_params(spec: MessageSpec, seed: int = 0) -> dict[str, Any]:
    """Initial trainable arrays of ``spec`` as a nested dict."""
    return nnx.to_pure_dict(nnx.state(build(spec, seed), nnx.Param))


@functools.lru_cache(maxsize=16)
def _graphdef(spec: MessageSpec) -> Any:
    return nnx.split(nnx.eval_shape(lambda: build(spec)))[0]


def apply(
    spec: MessageSpec,
    params: dict[str, Any],
    x: Array,
    idx: Array,
    carry: Array | None,
    links: Array | None = None,
) -> tuple[Array, Array | None]:
    """Pure forward pass of :class:`MessageNet` (jittable, params as data)."""
    return nnx.merge(_graphdef(spec), params)(x, idx, carry, links)


def param_count(spec: MessageSpec) -> int:
    """Trainable values of ``spec`` (closed form; tested against the module)."""
    h, w, d = spec.hidden, spec.width, spec.outputs
    groups = 1 + (spec.hazard_tokens > 0)
    enc_in = groups * spec.pools * h + spec.context + (w if spec.carry else 0)
    n = groups * (spec.phi_width + 1) * h + (enc_in + 1) * h
    n += (h + 1) * w + (w + h + 1) * h + (3 * h + 1) * h  # send, edge, update
    n += spec.layers * (h + 1) * h + (h + 1) * d
    return n + ((h + 1) * w if spec.carry else 0)


def count_leaves(params: dict[str, Any]) -> int:
    """Values in a params pytree."""
    return sum(int(a.size) for a in jax.tree.leaves(params))


def from_tensors(spec: MessageSpec, tensors: dict[str, Any]) -> dict[str, Any]:
    """The params dict of ``spec`` filled from a model file's flat tensors
    (``rho.0.kernel``: :meth:`MessageSpec.tensor_shapes`; names and shapes checked)."""
    check_tensors(spec, tensors)
    return params_from_tensors(lambda: build(spec), tensors)
