"""The model-file format: what a trained model is (:class:`ModelSpec`,
:class:`Normalizer`, :class:`TrainedModel`) and the limits a file must keep.

NumPy only (no JAX, no flax), so the deployment path
(:mod:`neuroflock.learning.numpy_infer`) can load a model without the training stack.
The folder layout and the loaders are :mod:`neuroflock.learning.modelio`'s, the
``model.json`` schema :mod:`neuroflock.learning.modelcheck`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MODEL_FORMAT = "neuroflock-model"
MODEL_VERSION = 1
WEIGHTS_FILE = "weights.safetensors"
META_FILE = "model.json"
PAPER_ARCHS = ("dnn", "lstm")
"""The paper's learned controllers (DNC-DNN, DNC-LSTM): those ``reproduce`` trains."""
ARCHS = (*PAPER_ARCHS, "set")
"""The architectures of :class:`ModelSpec` (``set``: neighbourhood tokens, not the paper's),
those the package's training recipes build."""
MESSAGE_ARCH = "message"
"""The message-passing model's arch (:class:`MessageSpec`, trained by a study)."""
FILE_ARCHS = (*ARCHS, MESSAGE_ARCH)
"""Every arch a model file may name."""
ACTIVATIONS = ("sigmoid", "relu", "tanh")
ENCODINGS = ("absolute", "relative", "tokens")
"""Feature encodings (as :data:`neuroflock.learning.features.ENCODINGS`; repeated here so
the loader needs no JAX; a test keeps the two equal)."""
DIMS = (2, 3)
PHI_INPUTS = ("pv", "geo")
"""What a ``set`` model's phi sees of a token: ``pv`` its position and velocity; ``geo``
also the distance, the inverse-distance vector and the radial speed (:func:`geo_inputs`)."""
GEO_EPS = 0.01
"""Softening of ``geo``'s distance (normalised units squared): finite at a zero token."""
"""Spatial dimensions a model can act in (the scenarios')."""

# Bounds of the model.json schema (:func:`check_meta`). Generous for real models (the
# paper's have under 32,000 parameters) but small enough that a hostile file is refused
# before anything is allocated from its numbers.
MAX_META_BYTES = 16 * 2**20
"""Largest ``model.json`` read (bytes); its history and metrics are well under 1 MiB."""
MAX_JSON_DEPTH = 32
"""Deepest nesting of lists/objects accepted in ``model.json``."""
MAX_HEADER_BYTES = 2**20
"""Largest safetensors header (bytes); 64 layers of names and shapes take about 20 KiB."""
MAX_INPUTS = 4096
MAX_HIDDEN = 4096
MAX_LAYERS = 64
MAX_WINDOW = 100_000
MAX_NEIGHBORS = 1024
MAX_ETA = 10_000
MAX_PARAMETERS = 2**26
"""Most trainable parameters a model may have (256 MiB of float32)."""
MAX_MAGNITUDE = 1e6
"""Largest dt, vmax or amax accepted (the plant's units)."""
F32_MAX = float(np.finfo(np.float32).max)


class TokenLayout:
    """The token geometry of a set-style input, shared by :class:`ModelSpec` and the
    message-passing spec: a subclass has ``inputs``, ``outputs``, ``tokens``,
    ``hazard_tokens`` and ``phi_inputs``."""

    inputs: int
    outputs: int
    tokens: int
    hazard_tokens: int
    phi_inputs: str

    @property
    def token_size(self) -> int:
        """Values per neighbour token of a ``set`` model: mask, position, velocity."""
        return 1 + 2 * self.outputs

    @property
    def phi_width(self) -> int:
        """Values phi takes per token: ``2 d`` (``pv``) or ``3 d + 2`` (``geo``)."""
        return 2 * self.outputs + (self.outputs + 2 if self.phi_inputs == "geo" else 0)

    @property
    def pools(self) -> int:
        """Pools of phi over the tokens: mean and max, and for ``geo`` the sum / K."""
        return 3 if self.phi_inputs == "geo" else 2

    @property
    def context(self) -> int:
        """Context values after the tokens of a ``set`` model (own velocity, count, ...)."""
        return self.inputs - (self.tokens + self.hazard_tokens) * self.token_size


@dataclass(frozen=True)
class ModelSpec(TokenLayout):
    """Static architecture of a distributed neural controller (hashable).

    ``arch``: ``dnn`` (``layers`` dense hidden layers of ``hidden`` units, then a linear
    head) or ``lstm`` (``layers`` stacked LSTM layers of ``hidden`` cells, Keras gate
    layout, then a linear head on the last layer's output at every step).
    ``activation``: the DNN's hidden activation, or the LSTM's cell activation (the
    candidate and the output squashing; the gates stay sigmoid).
    ``inputs``/``outputs``: feature size F and acceleration dimension d.
    ``window``: LSTM training window W in control steps (0 for the DNN).
    ``set`` (beyond the paper, :class:`neuroflock.learning.models.SetNet`): the input is
    ``tokens`` neighbour tokens of ``1 + 2 d`` values (mask, relative position, relative
    velocity) then a context vector; ``phi`` (one layer of ``hidden``) maps every token,
    a masked mean and max pool them, ``rho`` (``layers`` x ``hidden``) and a linear head
    map the pools and the context to the acceleration.
    """

    arch: str
    inputs: int
    outputs: int
    hidden: int
    layers: int
    activation: str
    window: int = 0
    tokens: int = 0
    """Neighbour tokens K of a ``set`` model (0 for the DNN and LSTM)."""
    phi_inputs: str = "pv"
    """A ``set`` model's phi input (:data:`PHI_INPUTS`); ``geo`` adds a third, sum pool."""
    hazard_tokens: int = 0
    """World tokens after the neighbours' (a ``set`` model in a world with obstacles:
    ``tokens.HAZARD_TOKENS`` obstacle parts), mapped by their own phi (``psi``)."""

    @property
    def rho_inputs(self) -> int:
        """rho's input: every token group's pools of ``hidden``, then the context."""
        groups = 1 + (self.hazard_tokens > 0)
        return groups * self.pools * self.hidden + self.context

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"unknown arch {self.arch!r} (known: {', '.join(ARCHS)})")
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"unknown activation {self.activation!r} (known: {', '.join(ACTIVATIONS)})"
            )
        if min(self.inputs, self.outputs, self.hidden, self.layers) < 1:
            raise ValueError(f"sizes must be positive: {self}")
        if self.arch == "lstm" and self.window < 1:
            raise ValueError("an LSTM needs a training window >= 1")
        if self.phi_inputs not in PHI_INPUTS or (self.arch != "set" and self.phi_inputs != "pv"):
            raise ValueError(f"phi_inputs must be one of {PHI_INPUTS} (set only), got {self}")
        if self.hazard_tokens < 0 or (self.arch != "set" and self.hazard_tokens):
            raise ValueError(f"hazard_tokens must be >= 0 (set only), got {self}")
        if (self.arch == "set") != (self.tokens > 0) or self.tokens < 0:
            raise ValueError("a set model needs tokens >= 1, the DNN and LSTM tokens = 0")
        if self.arch == "set" and self.context < 1:
            raise ValueError(
                f"a set model of {self.tokens} tokens of {self.token_size} needs more than "
                f"{self.tokens * self.token_size} inputs, got {self.inputs}"
            )

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every trainable tensor (the safetensors contents)."""
        h, shapes = self.hidden, {}
        if self.arch == "set":
            # phi (one layer) sees a token's position and velocity; its mask only gates
            # the pools. rho has ``layers`` layers.
            shapes["phi.0.kernel"] = (self.phi_width, h)
            shapes["phi.0.bias"] = (h,)
            if self.hazard_tokens:
                shapes["psi.0.kernel"] = (self.phi_width, h)
                shapes["psi.0.bias"] = (h,)
            for i in range(self.layers):
                fan_in = self.rho_inputs if i == 0 else h
                shapes[f"rho.{i}.kernel"] = (fan_in, h)
                shapes[f"rho.{i}.bias"] = (h,)
        elif self.arch == "dnn":
            sizes = [self.inputs] + [h] * self.layers
            for i in range(self.layers):
                shapes[f"hidden.{i}.kernel"] = (sizes[i], h)
                shapes[f"hidden.{i}.bias"] = (h,)
        else:
            for i in range(self.layers):
                fan_in = self.inputs if i == 0 else h
                # Keras layout: gates i, f, g (candidate), o side by side in 4h columns.
                shapes[f"cells.{i}.kernel"] = (fan_in, 4 * h)
                shapes[f"cells.{i}.recurrent_kernel"] = (h, 4 * h)
                shapes[f"cells.{i}.bias"] = (4 * h,)
        shapes["head.kernel"] = (h, self.outputs)
        shapes["head.bias"] = (self.outputs,)
        return shapes


@dataclass(frozen=True)
class MessageSpec(TokenLayout):
    """Static architecture of a message-passing model (hashable; the network is
    :class:`neuroflock.learning.message.MessageNet`).

    ``inputs``: the set layout's feature size F (``tokens`` neighbour tokens and
    ``hazard_tokens`` world tokens of ``1 + 2 d`` values, then the context);
    ``outputs``: d; ``hidden``: width of phi, the state h and rho; ``layers``: rho's
    hidden layers; ``rounds``: M exchanges per control step; ``width``: W, values per
    message; ``carry``: whether a message state of width W is kept across steps.
    """

    inputs: int
    outputs: int
    tokens: int
    hidden: int = 64
    layers: int = 2
    rounds: int = 2
    width: int = 16
    carry: bool = False
    hazard_tokens: int = 0
    phi_inputs: str = "geo"
    activation: str = "relu"

    def __post_init__(self) -> None:
        if min(self.inputs, self.outputs, self.tokens, self.hidden, self.layers, self.width) < 1:
            raise ValueError(f"message model sizes must be positive: {self}")
        if self.rounds < 0 or self.hazard_tokens < 0:
            raise ValueError(f"rounds and hazard_tokens must be >= 0: {self}")
        if self.phi_inputs not in PHI_INPUTS:
            raise ValueError(f"phi_inputs is pv or geo, got {self.phi_inputs!r}")
        if self.context < 1:
            raise ValueError(f"{self.inputs} inputs leave no context after the tokens")

    @property
    def arch(self) -> str:
        return MESSAGE_ARCH

    @property
    def bytes_per_step(self) -> int:
        """Bytes an agent sends per control step (float32 messages, one per round)."""
        return 4 * self.width * self.rounds

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every trainable tensor (the flax module's paths)."""
        h, w = self.hidden, self.width
        groups = 1 + (self.hazard_tokens > 0)
        enc_in = groups * self.pools * h + self.context + (w if self.carry else 0)
        layers = [("phi", self.phi_width, h)]
        if self.hazard_tokens:
            layers.append(("psi.0", self.phi_width, h))
        layers += [("enc", enc_in, h), ("send", h, w), ("edge", w + h, h), ("update", 3 * h, h)]
        layers += [(f"rho.{i}", h, h) for i in range(self.layers)]
        layers.append(("head", h, self.outputs))
        if self.carry:
            layers.append(("keep.0", h, w))
        shapes = {}
        for name, fan_in, fan_out in layers:
            shapes[f"{name}.kernel"] = (fan_in, fan_out)
            shapes[f"{name}.bias"] = (fan_out,)
        return shapes


def param_count(spec: ModelSpec | MessageSpec) -> int:
    """Number of trainable parameters of ``spec``.

    DNN: ``F h + h + (L-1)(h^2 + h) + h d + d``; with h = 64, L = 5, d = 2 that is
    ``64 F + 16,834`` (F = 24 -> 18,370, the paper's figure); the 3D DNN (h = 84,
    L = 5, F = 36, d = 3) has 31,923. LSTM (Keras): ``4 h (F + h + 1)`` for the first
    layer, ``4 h (2h + 1)`` for each further one, plus the head ``h d + d``; 2 x 34
    with F = 24 gives 17,478.
    """
    return sum(math.prod(s) for s in spec.tensor_shapes().values())


@dataclass(frozen=True)
class Normalizer:
    """Per-feature affine normaliser ``(x - mean) / std``; arrays ``(F,)`` float32."""

    mean: np.ndarray
    std: np.ndarray
    floor: float

    @classmethod
    def fit(cls, x: np.ndarray, floor: float = 1e-3) -> Normalizer:
        """Fit on samples ``x (..., F)`` (every axis but the last is a sample axis).

        ``floor`` bounds each std from below: under the relative encoding the
        self-position slot is identically zero and would divide by zero.
        """
        flat = np.asarray(x).reshape(-1, np.shape(x)[-1])
        # float64 accumulation: a million float32 samples lose digits otherwise.
        mean = flat.mean(axis=0, dtype=np.float64)
        std = np.sqrt(np.maximum(flat.var(axis=0, dtype=np.float64), 0.0))
        return cls(mean.astype(np.float32), np.maximum(std, floor).astype(np.float32), float(floor))

    def to_json(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "floor": self.floor}

    @classmethod
    def from_json(cls, data: dict[str, Any], size: int) -> Normalizer:
        mean = np.asarray(data["mean"], np.float32)
        std = np.asarray(data["std"], np.float32)
        if mean.shape != (size,) or std.shape != (size,):
            raise ValueError(f"normaliser of size {mean.shape} / {std.shape}, expected {size}")
        if not (np.all(np.isfinite(mean)) and np.all(std > 0)):
            raise ValueError("normaliser has non-finite means or non-positive stds")
        return cls(mean, std, float(data.get("floor", 0.0)))


@dataclass(frozen=True)
class TrainedModel:
    """A trained controller as plain NumPy arrays and metadata.

    ``tensors``: name -> float32 array (:meth:`ModelSpec.tensor_shapes`);
    ``x_norm``/``y_norm``: input (features) and output (acceleration) normalisers;
    ``meta``: the rest of ``model.json`` (``features``, ``scenario``, ``plant``,
    ``data``, ``training``, ``metrics``).
    """

    spec: ModelSpec | MessageSpec
    tensors: dict[str, np.ndarray]
    x_norm: Normalizer
    y_norm: Normalizer
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def encoding(self) -> str:
        return str(self.meta["features"]["encoding"])

    @property
    def neighbors(self) -> int:
        return int(self.meta["features"]["neighbors"])

    @property
    def radius(self) -> float:
        """Sensing radius of token features (0: the slot encodings have none)."""
        return float(self.meta["features"].get("radius", 0.0))

    @property
    def scenario(self) -> str:
        return str(self.meta["scenario"]["name"])

    @property
    def amax(self) -> float:
        return float(self.meta["plant"]["amax"])


def check_tensors(spec: ModelSpec | MessageSpec, tensors: dict[str, np.ndarray]) -> None:
    """Raise ValueError unless ``tensors`` has exactly the names and shapes of ``spec``."""
    want = spec.tensor_shapes()
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    if missing or extra:
        raise ValueError(f"tensors missing {missing} / unexpected {extra}")
    for name, shape in want.items():
        if tuple(np.shape(tensors[name])) != shape:
            raise ValueError(f"tensor {name} has shape {np.shape(tensors[name])}, expected {shape}")


def seed_blocks(seeds: Any) -> list[dict[str, Any]]:
    """A model's (or dataset's) ``data.seeds`` as a list of ``{"seed", "runs"}`` blocks:
    one dataset gives one block, data aggregated by DAgger a list of them; empty or
    missing gives none."""
    if not seeds:
        return []
    return [seeds] if isinstance(seeds, dict) else list(seeds)
