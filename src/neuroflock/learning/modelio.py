"""A trained model on disk: a folder with ``weights.safetensors`` and ``model.json``.

NumPy only (no JAX, no flax), so the deployment path
(:mod:`neuroflock.learning.numpy_infer`) can load a model without the training stack.

Layout of ``MODEL/``:

- ``weights.safetensors``: the network's tensors, float32, named by their path in the
  flax module (``hidden.0.kernel``, ``cells.1.recurrent_kernel``, ``head.bias``, ...).
  Safetensors is a flat header plus raw buffers: reading it executes no code.
- ``model.json``: ``format`` (:data:`MODEL_FORMAT`) and ``format_version``
  (:data:`MODEL_VERSION`), the package version, ``architecture`` (arch, inputs,
  outputs, hidden, layers, activation, window, parameter count), ``normalizer``
  (per-feature mean and std of inputs and outputs, fitted on the training runs only,
  and the std floor), ``features`` (encoding, neighbours, size), ``scenario`` (name,
  dim), ``plant`` (dt, eta, vmax, amax of the training data), ``data`` (path, seeds,
  run indices used for training and validation), ``training`` (the training config),
  ``metrics``, ``history`` (per epoch: epoch, train loss, validation loss, seconds)
  and, after DAgger, ``dagger`` (per round); ``weights_sha256`` ties the JSON to its
  weights file.
- ``checkpoint.safetensors`` (training only, ignored by the loaders): the state to
  resume or extend training (:mod:`neuroflock.workflows.train`).

``model.json`` is written last, so a folder with a ``model.json`` is complete. Every
problem with a folder (missing file, corrupt JSON or weights, foreign format, tensors
that do not fit the stated architecture) raises :class:`~neuroflock.core.errors.FileFormatError`
with a one-line message.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.core.io import atomic_path, write_json
from neuroflock.core.version import __version__

MODEL_FORMAT = "neuroflock-model"
MODEL_VERSION = 1
WEIGHTS_FILE = "weights.safetensors"
META_FILE = "model.json"
ARCHS = ("dnn", "lstm")
ACTIVATIONS = ("sigmoid", "relu", "tanh")


@dataclass(frozen=True)
class ModelSpec:
    """Static architecture of a distributed neural controller (hashable).

    ``arch``: ``dnn`` (``layers`` dense hidden layers of ``hidden`` units, then a linear
    head) or ``lstm`` (``layers`` stacked LSTM layers of ``hidden`` cells, Keras gate
    layout, then a linear head on the last layer's output at every step).
    ``activation``: the DNN's hidden activation, or the LSTM's cell activation (the
    candidate and the output squashing; the gates stay sigmoid).
    ``inputs``/``outputs``: feature size F and acceleration dimension d.
    ``window``: LSTM training window W in control steps (0 for the DNN).
    """

    arch: str
    inputs: int
    outputs: int
    hidden: int
    layers: int
    activation: str
    window: int = 0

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

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every trainable tensor (the safetensors contents)."""
        h, shapes = self.hidden, {}
        if self.arch == "dnn":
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


def param_count(spec: ModelSpec) -> int:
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

    spec: ModelSpec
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
    def scenario(self) -> str:
        return str(self.meta["scenario"]["name"])

    @property
    def amax(self) -> float:
        return float(self.meta["plant"]["amax"])


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_model(path: str | Path, model: TrainedModel) -> Path:
    """Write ``model`` into the folder ``path`` (created); each file atomically.

    The weights go first and ``model.json`` (with the weights' SHA-256) last.
    """
    from safetensors.numpy import save

    check_tensors(model.spec, model.tensors)
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: np.ascontiguousarray(v, np.float32) for k, v in model.tensors.items()}
    with atomic_path(out / WEIGHTS_FILE) as tmp:
        tmp.write_bytes(save(tensors, metadata={"format": MODEL_FORMAT}))
    arch = asdict(model.spec)
    arch["parameters"] = param_count(model.spec)
    doc = {
        "format": MODEL_FORMAT,
        "format_version": MODEL_VERSION,
        "package_version": __version__,
        "architecture": arch,
        "normalizer": {"inputs": model.x_norm.to_json(), "outputs": model.y_norm.to_json()},
        **model.meta,
        "weights_sha256": _sha256(out / WEIGHTS_FILE),
    }
    write_json(out / META_FILE, doc)
    return out


def check_tensors(spec: ModelSpec, tensors: dict[str, np.ndarray]) -> None:
    """Raise ValueError unless ``tensors`` has exactly the names and shapes of ``spec``."""
    want = spec.tensor_shapes()
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    if missing or extra:
        raise ValueError(f"tensors missing {missing} / unexpected {extra}")
    for name, shape in want.items():
        if tuple(np.shape(tensors[name])) != shape:
            raise ValueError(f"tensor {name} has shape {np.shape(tensors[name])}, expected {shape}")


def read_meta(path: str | Path) -> dict[str, Any]:
    """The parsed ``model.json`` of the model folder ``path`` (format checked)."""
    folder = Path(path)
    meta_path = folder / META_FILE
    if not folder.is_dir() or not meta_path.is_file():
        raise FileFormatError(f"{str(folder)!r} is not a model folder (no {META_FILE})")
    try:
        doc = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"{str(meta_path)!r} is not readable JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else None
        raise FileFormatError(f"{str(meta_path)!r} has format {got!r}, expected {MODEL_FORMAT!r}")
    if doc.get("format_version") != MODEL_VERSION:
        raise FileFormatError(
            f"{str(meta_path)!r} has format version {doc.get('format_version')!r}; this "
            f"neuroflock reads version {MODEL_VERSION}"
        )
    return doc


def load_model(path: str | Path) -> TrainedModel:
    """Read the model folder ``path``; FileFormatError (one line) for any problem."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    folder = Path(path)
    doc = read_meta(folder)
    where = str(folder)
    try:
        a = doc["architecture"]
        spec = ModelSpec(
            arch=a["arch"],
            inputs=int(a["inputs"]),
            outputs=int(a["outputs"]),
            hidden=int(a["hidden"]),
            layers=int(a["layers"]),
            activation=a["activation"],
            window=int(a.get("window", 0)),
        )
        x_norm = Normalizer.from_json(doc["normalizer"]["inputs"], spec.inputs)
        y_norm = Normalizer.from_json(doc["normalizer"]["outputs"], spec.outputs)
        feats, scen, plant = doc["features"], doc["scenario"], doc["plant"]
        if int(feats["size"]) != spec.inputs:
            raise ValueError(f"feature size {feats['size']} != network inputs {spec.inputs}")
        if int(scen["dim"]) != spec.outputs:
            raise ValueError(f"scenario dim {scen['dim']} != network outputs {spec.outputs}")
        float(plant["amax"])
    except (KeyError, TypeError, ValueError) as exc:
        raise FileFormatError(f"model {where!r} has an invalid model.json: {exc}") from None
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise FileFormatError(f"model {where!r} has no {WEIGHTS_FILE}")
    if doc.get("weights_sha256") != _sha256(weights):
        raise FileFormatError(
            f"model {where!r}: {WEIGHTS_FILE} does not match model.json (corrupt or replaced)"
        )
    try:
        tensors = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as exc:
        raise FileFormatError(f"model {where!r}: unreadable {WEIGHTS_FILE}: {exc}") from None
    try:
        check_tensors(spec, tensors)
    except ValueError as exc:
        raise FileFormatError(f"model {where!r} does not fit its architecture: {exc}") from None
    for name, t in tensors.items():
        if t.dtype != np.float32 or not np.all(np.isfinite(t)):
            raise FileFormatError(f"model {where!r}: tensor {name} is not finite float32")
    keep = ("architecture", "normalizer", "format", "format_version", "weights_sha256")
    meta = {k: v for k, v in doc.items() if k not in keep}
    return TrainedModel(spec, tensors, x_norm, y_norm, meta)
