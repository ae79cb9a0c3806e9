"""NumPy-only reference of a message-passing model (issue #41), as one robot runs it.

The JAX network (:mod:`neuroflock.learning.message`) is one control step of the whole
flock. On a robot the step is four functions of that agent alone, with a radio
exchange between them:

>>> agent = MessagePolicy.load("runs/message/predator-m2/model")   # doctest: +SKIP
>>> h = agent.encode(features_i, carry_i)      # what agent i senses -> its state
>>> for _ in range(agent.rounds):
...     m_i = agent.send(h)                   # broadcast these W float32 values
...     msgs = ...                            # (k, W): the message of each sensed slot
...     h = agent.receive(h, features_i, msgs)
>>> acc_i, carry_i = agent.decode(h)           # |acc_i| <= amax

``features_i (F,)`` are the set model's raw tokens and context
(:func:`~neuroflock.learning.numpy_infer.encode_tokens`, ``tokens=agent.tokens``,
``radius=agent.radius``); row s of ``msgs`` is the message of the agent in the s-th
kNN slot of i's tokens (nearest first, :func:`sensing_graph`); a slot out of view (its
token's mask 0) may hold anything. ``carry_i`` is ``None`` without a carry. Every
function also takes leading agent axes (``(n, F)``, ``(n, k, W)``), so
:func:`flock_step` runs a whole flock at once and equals the JAX step to float32
round-off (tested to 1e-5). An agent sends :attr:`MessagePolicy.bytes_per_step` bytes
per control step (``4 W M``), the ``messages`` entry of ``model.json``.

It depends on NumPy and ``numpy_infer`` only: copy both files into one folder on the
robot. Loading reads ``model.json`` and ``weights.safetensors`` (checked: format, the
weights' SHA-256, every size, the tensors' names and shapes); nothing is executed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

try:  # inside the package
    from neuroflock.learning.numpy_infer import (
        FileFormatError,
        bound_norm,
        check_normalizers,
        read_meta,
        read_normalizers,
        read_safetensors,
    )
except ImportError:  # a standalone copy beside numpy_infer.py
    from numpy_infer import (  # type: ignore[no-redef]
        FileFormatError,
        bound_norm,
        check_normalizers,
        read_meta,
        read_normalizers,
        read_safetensors,
    )

GEO_EPS = np.float32(0.01)
"""Softening of the ``geo`` distance (as ``modelspec.GEO_EPS``; a test keeps them equal)."""
MAX_SIZE = 4096
"""Largest token count, width, hidden size or input size accepted from a file."""


def _int(a: dict[str, Any], key: str, low: int, default: int | None = None) -> int:
    v = a.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= MAX_SIZE:
        raise ValueError(f"architecture.{key} must be an integer in [{low}, {MAX_SIZE}]")
    return v


def message_shapes(a: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor of a message ``architecture`` entry (as
    ``MessageSpec.tensor_shapes``), after its sizes are checked (ValueError)."""
    f, d, k = _int(a, "inputs", 1), _int(a, "outputs", 2), _int(a, "tokens", 1)
    h, w, layers = _int(a, "hidden", 1), _int(a, "width", 1), _int(a, "layers", 1)
    hz = _int(a, "hazard_tokens", 0, 0)
    _int(a, "rounds", 0)
    if d > 3 or a.get("activation") != "relu" or not isinstance(a.get("carry"), bool):
        raise ValueError("a message model is 2D or 3D, relu, with a boolean carry")
    if a.get("phi_inputs", "pv") not in ("pv", "geo"):
        raise ValueError(f"unknown phi_inputs {a.get('phi_inputs')!r:.40}")
    geo = a.get("phi_inputs", "pv") == "geo"
    context = f - (k + hz) * (1 + 2 * d)
    if context < 1:
        raise ValueError(f"{f} inputs leave no context after {k + hz} tokens")
    phi = 3 * d + 2 if geo else 2 * d
    enc_in = (1 + (hz > 0)) * (3 if geo else 2) * h + context + (w if a["carry"] else 0)
    layers_ = [("phi", phi, h), *([("psi.0", phi, h)] if hz else [])]
    layers_ += [("enc", enc_in, h), ("send", h, w), ("edge", w + h, h), ("update", 3 * h, h)]
    layers_ += [(f"rho.{i}", h, h) for i in range(layers)]
    layers_ += [("head", h, d), *([("keep.0", h, w)] if a["carry"] else [])]
    shapes: dict[str, tuple[int, ...]] = {}
    for name, fan_in, fan_out in layers_:
        shapes[f"{name}.kernel"] = (fan_in, fan_out)
        shapes[f"{name}.bias"] = (fan_out,)
    return shapes


def sensing_graph(pos: np.ndarray, tokens: int) -> np.ndarray:
    """The kNN slots of one flock, ``pos (n, d)`` -> ``idx (n, min(tokens, n - 1))``:
    every agent's nearest others, nearest first, ties to the lower index (the slots of
    :func:`~neuroflock.learning.numpy_infer.encode_tokens` and of the JAX kNN)."""
    pos = np.asarray(pos, np.float32)
    diff = pos[:, None, :] - pos[None, :, :]
    d2 = np.sum(diff * diff, axis=-1)
    np.fill_diagonal(d2, np.inf)
    return np.argsort(d2, axis=1, kind="stable")[:, : min(tokens, len(pos) - 1)]


class MessagePolicy:
    """One agent's message-passing controller in NumPy (float32); see the module doc.

    Shapes (any leading agent axes ``...``): features ``(..., F)`` raw (unnormalised),
    state ``h (..., hidden)``, message ``(..., W)``, carry ``(..., W)`` or None,
    acceleration ``(..., d)``.
    """

    def __init__(self, meta: dict[str, Any], tensors: dict[str, np.ndarray]):
        a = meta["architecture"]
        self.inputs, self.outputs = int(a["inputs"]), int(a["outputs"])
        self.tokens, self.hazard_tokens = int(a["tokens"]), int(a.get("hazard_tokens", 0))
        self.hidden, self.layers = int(a["hidden"]), int(a["layers"])
        self.rounds, self.width, self.carry = int(a["rounds"]), int(a["width"]), bool(a["carry"])
        self.geo = a.get("phi_inputs", "pv") == "geo"
        self.token_size = 1 + 2 * self.outputs
        self.radius = float(meta["features"]["radius"])
        self.amax = float(meta["plant"]["amax"])
        self.scenario = str(meta.get("scenario", {}).get("name", ""))
        read_normalizers(self, meta)
        self.t = tensors
        self._check(meta)

    def _check(self, meta: dict[str, Any]) -> None:
        """ValueError unless the numbers can drive an agent and agree with each other."""
        if not (np.isfinite(self.amax) and self.amax > 0):
            raise ValueError(f"plant.amax must be a finite number > 0, got {self.amax}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"features.radius must be a finite number > 0, got {self.radius}")
        check_normalizers(self)
        card = meta.get("messages")
        if card is not None and card.get("bytes_per_step") != self.bytes_per_step:
            raise ValueError(
                f"messages.bytes_per_step is {card.get('bytes_per_step')!r:.40}, the "
                f"architecture sends {self.bytes_per_step} (4 W M)"
            )

    @classmethod
    def load(cls, folder: str | Path) -> MessagePolicy:
        """Read ``model.json`` and ``weights.safetensors`` of a message model folder."""
        folder = Path(folder)
        try:
            meta = read_meta(folder)
            a = meta["architecture"]
            if a.get("arch") != "message":
                raise ValueError(f"arch {a.get('arch')!r:.40} is not a message-passing model")
            want = message_shapes(a)
            tensors = read_safetensors(folder / "weights.safetensors")
            got = {k: v.shape for k, v in tensors.items()}
            if got != want:
                bad = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
                raise ValueError(f"tensors do not fit the architecture: {', '.join(bad)[:200]}")
            policy = cls(meta, tensors)
        except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
            raise FileFormatError(f"cannot load model {str(folder)!r}: {exc}") from None
        return policy

    @classmethod
    def from_trained(cls, model: Any) -> MessagePolicy:
        """From an in-memory :class:`neuroflock.learning.modelio.TrainedModel`."""
        from dataclasses import asdict

        meta = {
            **model.meta,
            "architecture": {"arch": "message", **asdict(model.spec)},
            "normalizer": {"inputs": model.x_norm.to_json(), "outputs": model.y_norm.to_json()},
        }
        if {k: np.shape(v) for k, v in model.tensors.items()} != message_shapes(
            meta["architecture"]
        ):
            raise ValueError("tensors do not fit the architecture")
        return cls(meta, {k: np.asarray(v, np.float32) for k, v in model.tensors.items()})

    @property
    def bytes_per_step(self) -> int:
        """Bytes an agent broadcasts per control step: M messages of W float32."""
        return 4 * self.width * self.rounds

    def init_carry(self, *agents: int) -> np.ndarray | None:
        """The zero carry ``(*agents, W)``, or None for a model without one."""
        return np.zeros((*agents, self.width), np.float32) if self.carry else None

    def _dense(self, name: str, x: np.ndarray) -> np.ndarray:
        return x @ self.t[f"{name}.kernel"] + self.t[f"{name}.bias"]

    def _normalise(self, features: np.ndarray) -> np.ndarray:
        x = np.asarray(features, np.float32)
        if x.shape[-1] != self.inputs:
            raise ValueError(f"features of {x.shape[-1]} values, the model takes {self.inputs}")
        return (x - self.x_mean) / self.x_std

    def _phi(self, x: np.ndarray, first: int, count: int, layer: str) -> tuple[np.ndarray, ...]:
        """``layer`` (phi or psi) of tokens ``first .. first + count - 1`` of normalised
        ``x (..., F)``: ``(..., count, h)`` and their in-view gate ``(..., count, 1)``."""
        t = self.token_size
        tok = x[..., first * t : (first + count) * t].reshape(*x.shape[:-1], count, t)
        seen = tok[..., :1] > 0.5
        z = tok[..., 1:]
        if self.geo:  # models.geo_inputs: [p, v, r, p / r^2, (p . v) / r]
            d = self.outputs
            p, v = z[..., :d], z[..., d:]
            r2 = np.sum(p * p, axis=-1, keepdims=True) + GEO_EPS
            r = np.sqrt(r2)
            z = np.concatenate([p, v, r, p / r2, np.sum(p * v, axis=-1, keepdims=True) / r], -1)
        return np.maximum(self._dense(layer, z), 0), seen

    def encode(self, features: np.ndarray, carry: np.ndarray | None = None) -> np.ndarray:
        """The agent's state ``h (..., hidden)`` from what it senses (and its carry)."""
        x = self._normalise(features)
        k, hz = self.tokens, self.hazard_tokens
        groups = [(*self._phi(x, 0, k, "phi"), k)]
        if hz:
            groups.append((*self._phi(x, k, hz, "psi.0"), hz))
        parts = []
        for z, seen, count in groups:
            mean, top = _pool(z, seen)
            parts += [mean, top]
            if self.geo:  # the sum / count, as the JAX model orders it
                parts.append(mean * np.sum(seen, axis=-2, dtype=np.float32) / np.float32(count))
        parts.append(x[..., (k + hz) * self.token_size :])
        if self.carry:
            if carry is None or np.shape(carry)[-1] != self.width:
                raise ValueError(f"this model carries a state of {self.width} values")
            parts.append(np.asarray(carry, np.float32))
        return np.maximum(self._dense("enc", np.concatenate(parts, axis=-1)), 0)

    def send(self, h: np.ndarray) -> np.ndarray:
        """The message ``(..., W)`` float32 the agent broadcasts this round."""
        return self._dense("send", np.asarray(h, np.float32)).astype(np.float32)

    def receive(self, h: np.ndarray, features: np.ndarray, messages: np.ndarray) -> np.ndarray:
        """One round: the state after the messages ``(..., k, W)`` of the agents in its
        first ``k <= tokens`` kNN slots (nearest first; slots out of view ignored)."""
        msgs = np.asarray(messages, np.float32)
        k = msgs.shape[-2]
        if not 0 <= k <= self.tokens or msgs.shape[-1] != self.width:
            raise ValueError(f"messages (..., k <= {self.tokens}, {self.width}), got {msgs.shape}")
        z, seen = self._phi(self._normalise(features), 0, k, "phi")
        e = np.maximum(self._dense("edge", np.concatenate([msgs, z], axis=-1)), 0)
        mean, top = _pool(e, seen)
        return h + np.maximum(self._dense("update", np.concatenate([h, mean, top], -1)), 0)

    def decode(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The acceleration ``(..., d)`` bounded in norm by amax, and the new carry."""
        y = h
        for i in range(self.layers):
            y = np.maximum(self._dense(f"rho.{i}", y), 0)
        y = self._dense("head", y) * self.y_std + self.y_mean
        new = np.tanh(self._dense("keep.0", h)).astype(np.float32) if self.carry else None
        return bound_norm(y, self.amax).astype(np.float32), new


def _pool(z: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Masked mean and max over axis -2 (``message._pool``: inputs >= 0, so a 0 for an
    unseen token changes no max; both 0 when none is seen)."""
    zs = np.where(seen, z, np.float32(0))
    count = np.maximum(np.sum(seen, axis=-2, dtype=np.float32), np.float32(1))
    if z.shape[-2] == 0:
        return zs.sum(axis=-2) / count, zs.sum(axis=-2)
    return np.sum(zs, axis=-2) / count, np.max(zs, axis=-2)


def flock_step(
    agent: Any,
    features: np.ndarray,
    idx: np.ndarray,
    carry: np.ndarray | None = None,
    per_agent: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One control step of a flock of n agents, every agent running ``agent``'s
    functions and exchanging its messages along the sensing graph.

    ``features (n, F)`` raw, ``idx (n, k)`` every agent's kNN slots
    (:func:`sensing_graph`), ``carry (n, W)`` or None -> ``(acc (n, d), carry)``.
    ``agent``: a :class:`MessagePolicy` or anything with its ``rounds``, ``encode``,
    ``send``, ``receive`` and ``decode`` (the ONNX graphs'). ``per_agent``: call the
    functions once per agent on its own vectors, as n robots would, instead of once for
    all agents (the same numbers to round-off).
    """
    features, idx = np.asarray(features, np.float32), np.asarray(idx)
    n = features.shape[0]
    if idx.ndim != 2 or idx.shape[0] != n or (idx.size and not 0 <= idx.min() <= idx.max() < n):
        raise ValueError(f"idx must be (n, k) agent indices of the {n} agents, got {idx.shape}")
    if not per_agent:
        h = agent.encode(features, carry)
        for _ in range(agent.rounds):
            h = agent.receive(h, features, agent.send(h)[idx])
        return agent.decode(h)
    c = [None] * n if carry is None else np.asarray(carry, np.float32)
    hs = [agent.encode(features[i], c[i]) for i in range(n)]  # each robot on its own
    for _ in range(agent.rounds):
        sent = [agent.send(h) for h in hs]  # every agent broadcasts its (W,)
        table = np.stack(sent)  # (n, W): what is on the air this round
        hs = [agent.receive(hs[i], features[i], table[idx[i]]) for i in range(n)]
    out = [agent.decode(h) for h in hs]
    acc = np.stack([a for a, _ in out])
    return acc, None if out[0][1] is None else np.stack([b for _, b in out])


__all__ = ["MessagePolicy", "flock_step", "message_shapes", "sensing_graph"]
