"""NumPy-only inference of a trained DNC, for deployment on an agent.

This file depends on NumPy and the standard library only (it reads ``safetensors`` with
its own few-line parser and never imports JAX, flax or neuroflock), so it can be copied
next to a model folder and run on a robot. It reproduces the JAX controller
(:mod:`neuroflock.controllers.dnc`) to float32 round-off (tested to 1e-5).

>>> policy = NumpyPolicy.load("runs/models/basic-dnn")         # doctest: +SKIP
>>> carry = policy.init_carry(n)                                # () or (h, c)
>>> feats = encode(pos, vel, neighbors=policy.neighbors,        # (n, F) per agent
...                encoding=policy.encoding)
>>> acc, carry = policy.step(feats, carry)                      # (n, d), |acc| <= amax

A ``set`` model (``policy.arch == "set"``) takes :func:`encode_tokens` instead
(``tokens=policy.tokens, radius=policy.radius``, what else the agents sense as
:class:`Surroundings`).
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

try:  # inside the package: the package's user-facing error type
    from neuroflock.core.errors import FileFormatError
except ImportError:  # standalone copy

    class FileFormatError(ValueError):  # type: ignore[no-redef]
        """A model folder is missing, corrupt or foreign."""


MAX_FILE_BYTES = 1 << 28
"""Largest model.json or weights file read (256 MiB; the paper's models are ~100 KB)."""
MAX_HEADER_BYTES = 1 << 20
"""Largest safetensors JSON header read."""


def _check_policy(p: NumpyPolicy) -> None:
    """ValueError unless the loaded policy's numbers can drive an agent."""
    if not (np.isfinite(p.amax) and p.amax > 0):
        raise ValueError(f"plant.amax must be a finite number > 0, got {p.amax}")
    if p.encoding not in ("relative", "absolute", "tokens") or p.neighbors < 1:
        raise ValueError(f"unknown features {p.encoding!r} with {p.neighbors} neighbours")
    check_normalizers(p)


def read_normalizers(p: Any, meta: dict[str, Any]) -> None:
    """Set ``p.x_mean``, ``p.x_std``, ``p.y_mean``, ``p.y_std`` (float32) from
    ``meta["normalizer"]`` (checked by :func:`check_normalizers`)."""
    norm = meta["normalizer"]
    p.x_mean = np.asarray(norm["inputs"]["mean"], np.float32)
    p.x_std = np.asarray(norm["inputs"]["std"], np.float32)
    p.y_mean = np.asarray(norm["outputs"]["mean"], np.float32)
    p.y_std = np.asarray(norm["outputs"]["std"], np.float32)


def check_normalizers(p: Any) -> None:
    """ValueError unless ``p``'s normalizers are ``p.inputs`` / ``p.outputs`` finite
    numbers each, with stds > 0."""
    for name, v, size in (
        ("inputs mean", p.x_mean, p.inputs),
        ("inputs std", p.x_std, p.inputs),
        ("outputs mean", p.y_mean, p.outputs),
        ("outputs std", p.y_std, p.outputs),
    ):
        if v.shape != (size,) or not np.all(np.isfinite(v)):
            raise ValueError(f"normalizer {name} must be {size} finite numbers")
    if np.any(p.x_std <= 0) or np.any(p.y_std <= 0):
        raise ValueError("normalizer stds must be > 0")


def read_safetensors(path: str | Path) -> dict[str, np.ndarray]:
    """The float32 tensors of a ``.safetensors`` file, parsed with NumPy only.

    Format: an 8-byte little-endian header length, a JSON header
    ``{name: {dtype, shape, data_offsets}}``, then the raw little-endian buffers.
    """
    try:
        if Path(path).stat().st_size > MAX_FILE_BYTES:
            raise ValueError(f"larger than {MAX_FILE_BYTES} bytes")
        raw = Path(path).read_bytes()
        (size,) = struct.unpack("<Q", raw[:8])
        if size > min(len(raw) - 8, MAX_HEADER_BYTES):
            raise ValueError(f"header length {size} in a file of {len(raw)} bytes")
        header = json.loads(raw[8 : 8 + size])
        data = memoryview(raw)[8 + size :]
        out = {}
        for name, info in header.items():
            if name == "__metadata__":
                continue
            if info["dtype"] != "F32":
                raise ValueError(f"tensor {name} has dtype {info['dtype']}, expected F32")
            begin, end = info["data_offsets"]
            shape = tuple(int(s) for s in info["shape"])
            if not 0 <= begin <= end <= len(data) or end - begin != 4 * int(np.prod(shape)):
                raise ValueError(f"tensor {name} has bad offsets")
            out[name] = np.frombuffer(data[begin:end], "<f4").reshape(shape).astype(np.float32)
            if not np.all(np.isfinite(out[name])):
                raise ValueError(f"tensor {name} holds NaN or inf")
        return out
    except (
        OSError,
        struct.error,
        ValueError,
        KeyError,
        TypeError,
        AttributeError,
        RecursionError,
        UnicodeDecodeError,
    ) as exc:
        raise FileFormatError(f"{str(path)!r} is not a readable safetensors file: {exc}") from None


def read_meta(folder: Path) -> dict[str, Any]:
    """The parsed ``model.json`` of a model folder, after its format, version and the
    weights' SHA-256 are checked (ValueError or OSError otherwise; nothing executed)."""
    if (folder / "model.json").stat().st_size > MAX_FILE_BYTES:
        raise ValueError(f"model.json is larger than {MAX_FILE_BYTES} bytes")
    meta = json.loads((folder / "model.json").read_text())
    if not isinstance(meta, dict) or meta.get("format") != "neuroflock-model":
        raise ValueError("not a neuroflock-model file")
    if meta.get("format_version") != 1 or not isinstance(meta.get("architecture"), dict):
        raise ValueError("not a neuroflock-model version 1 with an architecture")
    if (folder / "weights.safetensors").stat().st_size > MAX_FILE_BYTES:
        raise ValueError(f"weights.safetensors is larger than {MAX_FILE_BYTES} bytes")
    weights = (folder / "weights.safetensors").read_bytes()
    if hashlib.sha256(weights).hexdigest() != meta.get("weights_sha256"):
        raise ValueError("weights.safetensors does not match model.json")
    return meta


def _tensor_shapes(a: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Expected tensor shapes of an ``architecture`` entry (as ``ModelSpec.tensor_shapes``)."""
    f, h, n, d = int(a["inputs"]), int(a["hidden"]), int(a["layers"]), int(a["outputs"])
    shapes: dict[str, tuple[int, ...]] = {}
    if a["arch"] == "set":
        hz = int(a.get("hazard_tokens", 0))
        context = f - (int(a["tokens"]) + hz) * (1 + 2 * d)
        if a.get("phi_inputs", "pv") not in ("pv", "geo"):
            raise ValueError(f"unknown phi_inputs {a.get('phi_inputs')!r:.40}")
        geo = a.get("phi_inputs", "pv") == "geo"
        width = 3 * d + 2 if geo else 2 * d
        shapes |= {"phi.0.kernel": (width, h), "phi.0.bias": (h,)}
        if hz:
            shapes |= {"psi.0.kernel": (width, h), "psi.0.bias": (h,)}
        pooled = (3 if geo else 2) * h * (2 if hz else 1)
        for i in range(n):
            shapes[f"rho.{i}.kernel"] = (pooled + context if i == 0 else h, h)
            shapes[f"rho.{i}.bias"] = (h,)
        return shapes | {"head.kernel": (h, d), "head.bias": (d,)}
    for i in range(n):
        fan_in = f if i == 0 else h
        if a["arch"] == "dnn":
            shapes |= {f"hidden.{i}.kernel": (fan_in, h), f"hidden.{i}.bias": (h,)}
        else:
            shapes |= {
                f"cells.{i}.kernel": (fan_in, 4 * h),
                f"cells.{i}.recurrent_kernel": (h, 4 * h),
                f"cells.{i}.bias": (4 * h,),
            }
    return shapes | {"head.kernel": (h, d), "head.bias": (d,)}


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # Split by sign so exp never overflows.
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e)).astype(x.dtype)


_ACT = {"sigmoid": _sigmoid, "relu": lambda x: np.maximum(x, 0), "tanh": np.tanh}


def bound_norm(x: np.ndarray, limit: float) -> np.ndarray:
    """Rescale rows ``x (..., d)`` longer than ``limit`` to length ``limit``."""
    sq = np.sum(x * x, axis=-1, keepdims=True)
    over = sq > limit * limit
    return np.where(over, x * (np.float32(limit) / np.sqrt(np.where(over, sq, 1.0))), x)


class NumpyPolicy:
    """A trained DNN or LSTM controller evaluated with NumPy (float32).

    ``step`` takes raw (unnormalised) features ``(n, F)`` of n agents and returns the
    bounded accelerations ``(n, d)`` and the new carry (``()`` for the DNN; ``(h, c)``
    each ``(n, layers, hidden)`` for the LSTM).
    """

    def __init__(self, meta: dict[str, Any], tensors: dict[str, np.ndarray]):
        a = meta["architecture"]
        self.arch: str = a["arch"]
        self.layers: int = int(a["layers"])
        self.hidden: int = int(a["hidden"])
        self.activation = _ACT[a["activation"]]
        self.inputs: int = int(a["inputs"])
        self.outputs: int = int(a["outputs"])
        self.tokens: int = int(a.get("tokens", 0))
        self.geo: bool = a.get("phi_inputs", "pv") == "geo"
        self.hazard_tokens: int = int(a.get("hazard_tokens", 0))
        self.encoding: str = meta["features"]["encoding"]
        self.neighbors: int = int(meta["features"]["neighbors"])
        self.radius: float = float(meta["features"].get("radius", 0.0))
        self.amax: float = float(meta["plant"]["amax"])
        read_normalizers(self, meta)
        self.t = tensors

    @classmethod
    def load(cls, folder: str | Path) -> NumpyPolicy:
        """Read ``model.json`` and ``weights.safetensors`` of a model folder."""
        folder = Path(folder)
        try:
            meta = read_meta(folder)
            if meta["architecture"].get("arch") == "message":
                raise ValueError(
                    "a message-passing model: load it with numpy_message.MessagePolicy "
                    "(its agents exchange messages)"
                )
            tensors = read_safetensors(folder / "weights.safetensors")
            want = _tensor_shapes(meta["architecture"])
            got = {k: v.shape for k, v in tensors.items()}
            if got != want:
                raise ValueError("tensors do not fit the architecture")
            policy = cls(meta, tensors)
            _check_policy(policy)
        except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
            raise FileFormatError(f"cannot load model {str(folder)!r}: {exc}") from None
        return policy

    @classmethod
    def from_trained(cls, model: Any) -> NumpyPolicy:
        """From an in-memory :class:`neuroflock.learning.modelio.TrainedModel`."""
        from dataclasses import asdict

        meta = {
            "architecture": asdict(model.spec),
            "normalizer": {"inputs": model.x_norm.to_json(), "outputs": model.y_norm.to_json()},
            **model.meta,
        }
        return cls(meta, model.tensors)

    def init_carry(self, n: int) -> tuple:
        """The zero carry for ``n`` agents."""
        if self.arch != "lstm":
            return ()
        z = np.zeros((n, self.layers, self.hidden), np.float32)
        return (z, z.copy())

    def _dense(self, name: str, x: np.ndarray) -> np.ndarray:
        return x @ self.t[f"{name}.kernel"] + self.t[f"{name}.bias"]

    def _set(self, x: np.ndarray) -> np.ndarray:
        """DeepSets over tokens (``models.SetNet``): masked pools of phi over the
        neighbour tokens (and of psi over the world's), then rho."""
        k, hz, t = self.tokens, self.hazard_tokens, 1 + 2 * self.outputs
        pools = self._pools(x[:, : k * t], k, "phi.0")
        if hz:
            pools += self._pools(x[:, k * t : (k + hz) * t], hz, "psi.0")
        y = np.concatenate([*pools, x[:, (k + hz) * t :]], axis=-1)
        for i in range(self.layers):
            y = self.activation(self._dense(f"rho.{i}", y))
        return y

    def _pools(self, block: np.ndarray, k: int, layer: str) -> list[np.ndarray]:
        t = 1 + 2 * self.outputs
        tok = block.reshape(block.shape[0], k, t)
        seen = tok[..., :1] > 0.5
        z = tok[..., 1:]
        if self.geo:  # [p, v, r, p / r^2, (p . v) / r], r^2 = |p|^2 + 0.01
            d = self.outputs
            p, v = z[..., :d], z[..., d:]
            r2 = np.sum(p * p, axis=-1, keepdims=True) + np.float32(0.01)
            r = np.sqrt(r2)
            z = np.concatenate([p, v, r, p / r2, np.sum(p * v, axis=-1, keepdims=True) / r], -1)
        z = self.activation(self._dense(layer, z))
        count = np.sum(seen, axis=1).astype(np.float32)
        mean = np.sum(np.where(seen, z, np.float32(0)), axis=1) / np.maximum(count, 1)
        top = np.max(np.where(seen, z, -np.inf), axis=1).astype(np.float32)
        top = np.where(count > 0, top, np.float32(0))
        return [mean, top, *([mean * count / np.float32(k)] if self.geo else [])]

    def step(self, features: np.ndarray, carry: tuple) -> tuple[np.ndarray, tuple]:
        """One control step of every agent: ``features (n, F)`` -> ``(acc (n, d), carry)``."""
        x = (np.asarray(features, np.float32) - self.x_mean) / self.x_std
        if self.arch == "dnn":
            for i in range(self.layers):
                x = self.activation(self._dense(f"hidden.{i}", x))
        elif self.arch == "set":
            x = self._set(x)
        else:
            h, c = carry
            hs, cs = [], []
            for i in range(self.layers):
                p = f"cells.{i}"
                z = (
                    x @ self.t[f"{p}.kernel"]
                    + h[:, i] @ self.t[f"{p}.recurrent_kernel"]
                    + self.t[f"{p}.bias"]
                )
                gi, gf, gg, go = np.split(z, 4, axis=-1)
                ci = _sigmoid(gf) * c[:, i] + _sigmoid(gi) * self.activation(gg)
                x = _sigmoid(go) * self.activation(ci)
                hs.append(x)
                cs.append(ci)
            carry = (np.stack(hs, axis=1), np.stack(cs, axis=1))
        y = self._dense("head", x) * self.y_std + self.y_mean
        return bound_norm(y, self.amax).astype(np.float32), carry


def encode(
    pos: np.ndarray,
    vel: np.ndarray,
    *,
    encoding: str = "relative",
    neighbors: int = 5,
    obstacle_points: np.ndarray | None = None,
    target: np.ndarray | None = None,
    pred_pos: np.ndarray | None = None,
    pred_vel: np.ndarray | None = None,
) -> np.ndarray:
    """Feature vectors ``(n, F)`` of one flock, the layout of ``neuroflock.learning.features``.

    ``pos``, ``vel``: ``(n, d)``; ``obstacle_points``: ``(n, d)`` each agent's closest
    obstacle boundary point (the obstacles scenario: an agent's range sensor gives it);
    ``target``: ``(d,)``; ``pred_pos``, ``pred_vel``: ``(d,)``. Neighbours are the
    ``neighbors`` nearest other agents, ties to the lower index.
    """
    pos = np.asarray(pos, np.float32)
    vel = np.asarray(vel, np.float32)
    n = pos.shape[0]
    diff = pos[:, None, :] - pos[None, :, :]
    d2 = np.sum(diff * diff, axis=-1)
    np.fill_diagonal(d2, np.inf)
    # A stable sort keeps the lower index first among equal distances.
    slots = np.concatenate([np.arange(n)[:, None], np.argsort(d2, axis=1, kind="stable")], 1)
    slots = slots[:, : neighbors + 1]
    origin = pos[:, None, :] if encoding == "relative" else np.zeros_like(pos)[:, None, :]
    blocks = [pos[slots] - origin, vel[slots]]
    if obstacle_points is not None:
        blocks.append(np.asarray(obstacle_points, np.float32)[slots] - origin)
    feats = [np.concatenate(blocks, axis=-1).reshape(n, -1)]
    if target is not None:
        feats.append(np.asarray(target, np.float32)[None, :] - origin[:, 0])
    if pred_pos is not None:
        feats.append(np.asarray(pred_pos, np.float32)[None, :] - origin[:, 0])
        feats.append(np.broadcast_to(np.asarray(pred_vel, np.float32), (n, pos.shape[1])))
    return np.concatenate(feats, axis=-1).astype(np.float32)


class Surroundings(NamedTuple):
    """What one flock's agents sense beyond each other (:func:`encode_tokens`); None:
    not in the scenario. (A NamedTuple: the standalone copy of this file is loaded
    without a module entry, which a dataclass needs.)

    Attributes:
      obstacle_points: ``(n, d)`` every agent's closest obstacle point.
      target: ``(d,)``.
      pred_pos, pred_vel: ``(d,)`` the predator.
      obstacle_parts: ``(dist (n, M), point (n, M, d))``, every agent's distance to
        each obstacle and its closest boundary point (what a range sensor gives).
    """

    obstacle_points: np.ndarray | None = None
    target: np.ndarray | None = None
    pred_pos: np.ndarray | None = None
    pred_vel: np.ndarray | None = None
    obstacle_parts: tuple[np.ndarray, np.ndarray] | None = None


def encode_tokens(
    pos: np.ndarray,
    vel: np.ndarray,
    *,
    tokens: int,
    radius: float,
    floor: int = 5,
    hazards: int = 4,
    world: Surroundings | None = None,
) -> np.ndarray:
    """Token features ``(n, F)`` of one flock, the layout of ``neuroflock.learning.tokens``.

    Every agent's ``tokens`` nearest others (ties to the lower index), those beyond
    ``radius`` past the ``floor`` nearest masked out, as ``[mask, p_j - p_i, v_j - v_i]``;
    then, with ``world.obstacle_parts``, ``hazards`` tokens ``[mask, q - p_i, -v_i]`` of
    its nearest obstacles within ``radius``; with ``world.pred_pos``, the predator's
    token ``[1, p_pred - p_i, v_pred - v_i]``; then ``[v_i, count / tokens]`` and the
    world blocks (as :func:`encode`).
    """
    w = world if world is not None else Surroundings()
    pos = np.asarray(pos, np.float32)
    vel = np.asarray(vel, np.float32)
    n, d = pos.shape
    tok, mask = _neighbour_tokens(pos, vel, tokens, radius, floor)
    feats = [tok.reshape(n, -1)]
    if w.obstacle_parts is not None:
        feats.append(_hazard_tokens(pos, vel, w.obstacle_parts, hazards, radius))
    if w.pred_pos is not None:  # the predator's token, always in view
        pp, pv = np.asarray(w.pred_pos, np.float32), np.asarray(w.pred_vel, np.float32)
        feats.append(np.concatenate([np.ones((n, 1), np.float32), pp - pos, pv - vel], -1))
    feats += [vel, mask.sum(axis=1, keepdims=True) / np.float32(tokens)]
    if w.obstacle_points is not None:
        feats.append(np.asarray(w.obstacle_points, np.float32) - pos)
    if w.target is not None:
        feats.append(np.asarray(w.target, np.float32)[None, :] - pos)
    if w.pred_pos is not None:
        feats.append(np.asarray(w.pred_pos, np.float32)[None, :] - pos)
        feats.append(np.broadcast_to(np.asarray(w.pred_vel, np.float32), (n, d)))
    return np.concatenate(feats, axis=-1).astype(np.float32)


def _neighbour_tokens(
    pos: np.ndarray, vel: np.ndarray, tokens: int, radius: float, floor: int
) -> tuple[np.ndarray, np.ndarray]:
    """The neighbour tokens ``(n, tokens, 1 + 2 d)`` (padded past n - 1) and their mask
    ``(n, min(tokens, n - 1))`` of :func:`encode_tokens`."""
    n, d = pos.shape
    k = min(tokens, n - 1)
    diff = pos[:, None, :] - pos[None, :, :]
    d2 = np.sum(diff * diff, axis=-1)
    np.fill_diagonal(d2, np.inf)
    idx = np.argsort(d2, axis=1, kind="stable")[:, :k]
    rel_p = pos[idx] - pos[:, None, :]
    rel_v = vel[idx] - vel[:, None, :]
    dist2 = np.sum(rel_p * rel_p, axis=-1)
    mask = ((np.arange(k)[None, :] < floor) | (dist2 <= np.float32(radius) ** 2)).astype(np.float32)
    tok = np.concatenate([mask[..., None], rel_p, rel_v], axis=-1) * mask[..., None]
    tok = np.concatenate([tok, np.zeros((n, tokens - k, 1 + 2 * d), np.float32)], axis=1)
    return tok, mask


def _hazard_tokens(
    pos: np.ndarray,
    vel: np.ndarray,
    parts: tuple[np.ndarray, np.ndarray],
    hazards: int,
    radius: float,
) -> np.ndarray:
    """The obstacle tokens ``(n, hazards (1 + 2 d))`` of :func:`encode_tokens`."""
    n, d = pos.shape
    dist = np.asarray(parts[0], np.float32)
    point = np.asarray(parts[1], np.float32)
    h = min(hazards, dist.shape[1])
    near = np.argsort(dist, axis=1, kind="stable")[:, :h]
    q = np.take_along_axis(point, near[..., None], axis=1) - pos[:, None, :]
    seen = (np.take_along_axis(dist, near, axis=1) <= np.float32(radius)).astype(np.float32)
    rel = np.broadcast_to(-vel[:, None, :], q.shape)
    otok = np.concatenate([seen[..., None], q, rel], axis=-1) * seen[..., None]
    otok = np.concatenate([otok, np.zeros((n, hazards - h, 1 + 2 * d), np.float32)], axis=1)
    return otok.reshape(n, -1)
