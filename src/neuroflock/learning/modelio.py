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

Loading treats both files as hostile: ``model.json`` is read with a size cap, its
nesting bounded and the whole document checked against a schema (:func:`check_meta`:
types, finite numbers in range, known names, sizes bounded so the implied parameter
count stays under :data:`MAX_PARAMETERS`) before any number in it sizes anything;
the weights file is bounded by that architecture before it is read and its header
checked against it (names, shapes, F32, buffer offsets) before a tensor is built.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.core.io import atomic_path, loads_json, write_json
from neuroflock.core.version import __version__

MODEL_FORMAT = "neuroflock-model"
MODEL_VERSION = 1
WEIGHTS_FILE = "weights.safetensors"
META_FILE = "model.json"
PAPER_ARCHS = ("dnn", "lstm")
"""The paper's learned controllers (DNC-DNN, DNC-LSTM): those ``reproduce`` trains."""
ARCHS = (*PAPER_ARCHS, "set")
"""Every model architecture (``set``: neighbourhood tokens, not the paper's)."""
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
    def radius(self) -> float:
        """Sensing radius of token features (0: the slot encodings have none)."""
        return float(self.meta["features"].get("radius", 0.0))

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
    if not arch["tokens"]:
        del arch["tokens"]  # DNN and LSTM files stay as they were
    if arch["phi_inputs"] == "pv":
        del arch["phi_inputs"]  # and so do the first set models
    if not arch["hazard_tokens"]:
        del arch["hazard_tokens"]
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


# ---------------------------------------------------------------------------------------
# The model.json schema. Everything a loader or a later stage relies on is checked here,
# before anything is sized from the file: a hostile or damaged file is refused in
# microseconds with the name of its first bad field, never with an allocation, a
# RecursionError or a ValueError from deep inside JAX.


class _SchemaError(Exception):
    """A ``model.json`` field breaks the schema; ``field`` is its dotted path."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field} {problem}")
        self.field = field
        self.problem = problem


def _type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _get(doc: dict[str, Any], key: str, field: str) -> Any:
    if key not in doc:
        raise _SchemaError(field, "is missing")
    return doc[key]


def _as_dict(value: Any, field: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _SchemaError(field, f"must be an object, got {_type_name(value)}")
    return value


def _as_int(value: Any, field: str, lo: int, hi: int | None = None) -> int:
    # bool is an int subclass: true/false are not counts.
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise _SchemaError(field, f"must be an integer {rng}, got {value!r:.40}")
    if hi is not None and value > hi:
        raise _SchemaError(field, f"must be an integer in {lo}..{hi}, got {value!r:.40}")
    return value


def _as_number(value: Any, field: str, *, positive: bool, hi: float = MAX_MAGNITUDE) -> float:
    """A finite number, > 0 (``positive``) or >= 0, at most ``hi``."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    # int -> float can overflow for a 300-digit integer; such a value is out of range.
    x = float(value) if ok and abs(value) <= hi else math.nan
    if not (math.isfinite(x) and (x > 0 if positive else x >= 0)):
        sign = "> 0" if positive else ">= 0"
        raise _SchemaError(
            field, f"must be a finite number {sign} and <= {hi:g}, got {value!r:.40}"
        )
    return x


def _as_choice(value: Any, field: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise _SchemaError(field, f"must be one of {', '.join(choices)}, got {value!r:.40}")
    return value


def _as_str(value: Any, field: str, max_len: int = 4096) -> str:
    if not isinstance(value, str) or not 0 < len(value) <= max_len:
        raise _SchemaError(field, f"must be a non-empty string, got {_type_name(value)}")
    return value


def _as_int_list(value: Any, field: str) -> list[int]:
    if not isinstance(value, list):
        raise _SchemaError(field, f"must be a list of integers >= 0, got {_type_name(value)}")
    return [_as_int(v, f"{field}[{i}]", 0) for i, v in enumerate(value)]


def _finite_f32(v: Any) -> bool:
    """Whether ``v`` is a JSON number that is finite as a float32."""
    # Compare before converting: float(10**400) raises OverflowError.
    return (
        isinstance(v, int | float)
        and not isinstance(v, bool)
        and abs(v) <= F32_MAX
        and math.isfinite(float(v))
    )


def _as_vector(value: Any, field: str, size: int, *, positive: bool) -> np.ndarray:
    """A list of ``size`` finite numbers (> 0 if ``positive``), as float32 ``(size,)``."""
    if not isinstance(value, list) or len(value) != size:
        got = f"{len(value)} entries" if isinstance(value, list) else _type_name(value)
        raise _SchemaError(field, f"must be a list of {size} numbers, got {got}")
    for i, v in enumerate(value):
        if not _finite_f32(v):
            raise _SchemaError(f"{field}[{i}]", f"must be a finite float32 number, got {v!r:.40}")
    out = np.asarray(value, np.float32)
    if positive and not np.all(out > 0):
        # 1e-50 is > 0 as a float64 but 0 as a float32: a division by zero later.
        raise _SchemaError(field, "must hold numbers > 0 (in float32)")
    return out


def seed_blocks(seeds: Any) -> list[dict[str, Any]]:
    """A model's (or dataset's) ``data.seeds`` as a list of ``{"seed", "runs"}`` blocks:
    one dataset gives one block, data aggregated by DAgger a list of them; empty or
    missing gives none."""
    if not seeds:
        return []
    return [seeds] if isinstance(seeds, dict) else list(seeds)


def _check_seed_block(block: Any, field: str) -> None:
    block = _as_dict(block, field)
    _as_int(_get(block, "seed", f"{field}.seed"), f"{field}.seed", 0)
    _as_int_list(_get(block, "runs", f"{field}.runs"), f"{field}.runs")


def _check_doc(doc: dict[str, Any]) -> tuple[ModelSpec, Normalizer, Normalizer]:
    """Check every field of a parsed ``model.json`` (format and version already checked).

    Returns the architecture and the input and output normalisers; raises
    :class:`_SchemaError` naming the first bad field.
    """
    a = _as_dict(_get(doc, "architecture", "architecture"), "architecture")
    arch = _as_choice(_get(a, "arch", "architecture.arch"), "architecture.arch", ARCHS)
    activation = _as_choice(
        _get(a, "activation", "architecture.activation"), "architecture.activation", ACTIVATIONS
    )
    sizes = {}
    for key, lo, hi in (
        ("inputs", 1, MAX_INPUTS),
        ("outputs", min(DIMS), max(DIMS)),
        ("hidden", 1, MAX_HIDDEN),
        ("layers", 1, MAX_LAYERS),
    ):
        sizes[key] = _as_int(_get(a, key, f"architecture.{key}"), f"architecture.{key}", lo, hi)
    window = _as_int(a.get("window", 0), "architecture.window", 1 if arch == "lstm" else 0)
    if window > MAX_WINDOW:
        raise _SchemaError("architecture.window", f"must be at most {MAX_WINDOW}, got {window}")
    tokens = _as_int(a.get("tokens", 0), "architecture.tokens", 0, MAX_NEIGHBORS)
    if (arch == "set") != (tokens > 0):
        raise _SchemaError(
            "architecture.tokens", f"must be >= 1 for a set model and 0 otherwise, got {tokens}"
        )
    hazards = _as_int(a.get("hazard_tokens", 0), "architecture.hazard_tokens", 0, MAX_NEIGHBORS)
    if hazards and arch != "set":
        raise _SchemaError(
            "architecture.hazard_tokens", f"is {hazards}, but only a set model has them"
        )
    if arch == "set" and sizes["inputs"] <= (tokens + hazards) * (1 + 2 * sizes["outputs"]):
        raise _SchemaError(
            "architecture.inputs",
            f"is {sizes['inputs']}: {tokens + hazards} tokens of {1 + 2 * sizes['outputs']} "
            "leave no context",
        )
    if "parameters" in a:  # informational (the weights file is checked against the shapes)
        _as_int(a["parameters"], "architecture.parameters", 0)
    phi = _as_choice(a.get("phi_inputs", "pv"), "architecture.phi_inputs", PHI_INPUTS)
    if phi != "pv" and arch != "set":
        raise _SchemaError("architecture.phi_inputs", f"is {phi!r}, but only a set model has phi")
    spec = ModelSpec(
        arch=arch,
        activation=activation,
        window=window,
        tokens=tokens,
        phi_inputs=phi,
        hazard_tokens=hazards,
        **sizes,
    )
    count = param_count(spec)
    if count > MAX_PARAMETERS:
        raise _SchemaError(
            "architecture",
            f"implies {count:,} parameters, more than the {MAX_PARAMETERS:,} this loader accepts",
        )

    norm = _as_dict(_get(doc, "normalizer", "normalizer"), "normalizer")
    norms = []
    for key, size in (("inputs", spec.inputs), ("outputs", spec.outputs)):
        field = f"normalizer.{key}"
        n = _as_dict(_get(norm, key, field), field)
        mean = _as_vector(_get(n, "mean", f"{field}.mean"), f"{field}.mean", size, positive=False)
        std = _as_vector(_get(n, "std", f"{field}.std"), f"{field}.std", size, positive=True)
        floor = _as_number(n.get("floor", 0.0), f"{field}.floor", positive=False)
        norms.append(Normalizer(mean, std, floor))

    feats = _as_dict(_get(doc, "features", "features"), "features")
    encoding = _as_choice(
        _get(feats, "encoding", "features.encoding"), "features.encoding", ENCODINGS
    )
    neighbors = _as_int(
        _get(feats, "neighbors", "features.neighbors"), "features.neighbors", 0, MAX_NEIGHBORS
    )
    if (encoding == "tokens") != (arch == "set"):
        raise _SchemaError(
            "features.encoding", f"is {encoding!r}, which a {arch} model cannot take"
        )
    if arch == "set":
        if neighbors != tokens:
            raise _SchemaError(
                "features.neighbors", f"is {neighbors}, but the network takes {tokens} tokens"
            )
        _as_number(_get(feats, "radius", "features.radius"), "features.radius", positive=True)
    size = _as_int(_get(feats, "size", "features.size"), "features.size", 1, MAX_INPUTS)
    if size != spec.inputs:
        raise _SchemaError(
            "features.size", f"is {size}, but the network takes {spec.inputs} inputs"
        )

    scen = _as_dict(_get(doc, "scenario", "scenario"), "scenario")
    _as_str(_get(scen, "name", "scenario.name"), "scenario.name", 200)
    dim = _as_int(_get(scen, "dim", "scenario.dim"), "scenario.dim", min(DIMS), max(DIMS))
    if dim != spec.outputs:
        raise _SchemaError("scenario.dim", f"is {dim}, but the network has {spec.outputs} outputs")

    plant = _as_dict(_get(doc, "plant", "plant"), "plant")
    for key in ("dt", "vmax", "amax"):
        _as_number(_get(plant, key, f"plant.{key}"), f"plant.{key}", positive=True)
    _as_int(_get(plant, "eta", "plant.eta"), "plant.eta", 1, MAX_ETA)

    if "data" in doc:
        data = _as_dict(doc["data"], "data")
        seeds = data.get("seeds", [])
        # One dataset gives {"seed": s, "runs": [...]}; aggregated data a list of them.
        if isinstance(seeds, list):
            for i, block in enumerate(seeds):
                _check_seed_block(block, f"data.seeds[{i}]")
        else:
            _check_seed_block(seeds, "data.seeds")
        for key in ("train_runs", "val_runs"):
            if key in data:
                _as_int_list(data[key], f"data.{key}")
        if "path" in data and not isinstance(data["path"], str):
            raise _SchemaError("data.path", f"must be a string, got {_type_name(data['path'])}")
    for key in ("training", "metrics", "provenance", "held_out"):
        if key in doc:
            _as_dict(doc[key], key)
    for key in ("history", "dagger"):
        if key in doc and not isinstance(doc[key], list):
            raise _SchemaError(key, f"must be a list, got {_type_name(doc[key])}")
    if "package_version" in doc:
        _as_str(doc["package_version"], "package_version", 200)
    sha = _get(doc, "weights_sha256", "weights_sha256")
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise _SchemaError("weights_sha256", "must be 64 lowercase hex digits")
    return spec, norms[0], norms[1]


def check_meta(doc: Any, where: str = META_FILE) -> ModelSpec:
    """Check a parsed ``model.json`` against the schema; returns its :class:`ModelSpec`.

    Checked: format and version; architecture (known arch and activation, sizes within
    :data:`MAX_INPUTS`, :data:`MAX_HIDDEN`, :data:`MAX_LAYERS`, :data:`MAX_WINDOW`, and
    an implied parameter count within :data:`MAX_PARAMETERS`); normalisers (finite
    means, finite positive stds, one per input / output); ``features`` (a known
    encoding of :data:`ENCODINGS`, neighbours, size = inputs); ``scenario`` (name, dim
    2 or 3 = outputs); ``plant`` (dt, vmax, amax finite and > 0, eta an integer >= 1);
    ``data`` (seeds: ``{"seed": int, "runs": [int, ...]}`` or a list of those, train
    and validation run lists of ints); the types of ``training``, ``metrics``,
    ``history``, ``dagger``; and the weights' SHA-256. ``where`` names the file in the
    FileFormatError (one line, with the field's dotted path).
    """
    if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else None
        raise FileFormatError(f"{where!r} has format {got!r:.60}, expected {MODEL_FORMAT!r}")
    version = doc.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version != MODEL_VERSION:
        raise FileFormatError(
            f"{where!r} has format version {version!r:.40}; this neuroflock reads version "
            f"{MODEL_VERSION}"
        )
    try:
        spec, _, _ = _check_doc(doc)
    except _SchemaError as exc:
        raise FileFormatError(
            f"{where!r} has an invalid field {exc.field}: {exc.problem}"
        ) from None
    return spec


def check_model(model: TrainedModel) -> None:
    """ValueError (one line, naming the field) unless the in-memory ``model`` is sound.

    The checks of :func:`check_meta` on the document ``save_model`` would write, plus
    finite float32 tensors of exactly the architecture's names and shapes. For code
    that builds or edits a :class:`TrainedModel` in memory (the ONNX export).
    """
    doc = {
        **model.meta,
        "architecture": {**asdict(model.spec)},
        "normalizer": {"inputs": model.x_norm.to_json(), "outputs": model.y_norm.to_json()},
        "weights_sha256": "0" * 64,
    }
    try:
        spec, _, _ = _check_doc(doc)
    except _SchemaError as exc:
        raise ValueError(f"field {exc.field}: {exc.problem}") from None
    if spec != model.spec:  # defensive: the spec is rebuilt from the same fields
        raise ValueError(f"architecture {spec} differs from the model's {model.spec}")
    check_tensors(model.spec, model.tensors)
    for name, t in model.tensors.items():
        if np.asarray(t).dtype != np.float32 or not np.all(np.isfinite(t)):
            raise ValueError(f"tensor {name} is not finite float32")


def _read_capped(path: Path, cap: int) -> bytes:
    """The bytes of ``path``, refusing (FileFormatError) a file larger than ``cap``."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(cap + 1)
    except OSError as exc:
        raise FileFormatError(f"{str(path)!r} is not readable: {exc.strerror or exc}") from None
    if len(raw) > cap:
        raise FileFormatError(f"{str(path)!r} is larger than {cap:,} bytes: not a model file")
    return raw


def _nearby_model(folder: Path) -> str:
    """A hint naming the model folder a path one level too high or too low meant."""
    if folder.is_file() and (folder.parent / META_FILE).is_file():
        return f": use its folder {str(folder.parent)!r}"
    for up in (folder.parent, folder.parent.parent):
        if up != folder and (up / META_FILE).is_file():
            return f": use the model folder {str(up)!r}"
    if folder.is_dir():
        try:
            subs = sorted(p for p in folder.iterdir() if (p / META_FILE).is_file())
        except OSError:
            return ""
        if subs:
            named = ", ".join(repr(str(p)) for p in subs[:4])
            more = f" and {len(subs) - 4} more" if len(subs) > 4 else ""
            return f": it holds model folders, use one of {named}{more}"
    return ""


# Trained models that ship with the package: learning/shipped/NAME/{model.json,
# weights.safetensors}, read through importlib.resources so they travel with a wheel.
SHIPPED_PACKAGE = "neuroflock.learning"
SHIPPED_DIR = "shipped"


def shipped_root() -> Path:
    """The folder holding the shipped model folders (inside the installed package)."""
    from importlib.resources import files

    return Path(str(files(SHIPPED_PACKAGE) / SHIPPED_DIR))


def shipped_models() -> dict[str, Path]:
    """Shipped model name -> its folder, sorted by name (empty if none ship)."""
    root = shipped_root()
    if not root.is_dir():
        return {}
    return {p.name: p for p in sorted(root.iterdir()) if (p / META_FILE).is_file()}


def resolve_model(path: str | Path) -> Path:
    """The model folder ``path`` names: the path itself when it exists (a path always
    wins), else the shipped model of that name (``basic-dnn``), else ``path`` unchanged
    (so that reading it fails with the usual message and its hint)."""
    folder = Path(path)
    if folder.exists():
        return folder
    text = str(path)
    if "/" not in text and "\\" not in text:
        shipped = shipped_models().get(text)
        if shipped is not None:
            return shipped
    return folder


def _shipped_hint(folder: Path) -> str:
    """For a missing bare name: the shipped names, so a typo shows what exists."""
    text = str(folder)
    if folder.exists() or "/" in text:
        return ""
    names = list(shipped_models())
    return f" and no shipped model has that name (shipped: {', '.join(names)})" if names else ""


def read_meta(path: str | Path) -> dict[str, Any]:
    """The parsed and schema-checked ``model.json`` of the model folder ``path``.

    The file is read with a size cap (:data:`MAX_META_BYTES`) and its nesting bounded
    (:data:`MAX_JSON_DEPTH`); then :func:`check_meta`. Any problem is a
    FileFormatError naming the file (and the field).
    """
    folder = resolve_model(path)
    meta_path = folder / META_FILE
    if not folder.is_dir() or not meta_path.is_file():
        raise FileFormatError(
            f"{str(folder)!r} is not a model folder (no {META_FILE})"
            f"{_shipped_hint(folder) or _nearby_model(folder)}"
        )
    doc = loads_json(_read_capped(meta_path, MAX_META_BYTES), str(meta_path), MAX_JSON_DEPTH)
    check_meta(doc, str(meta_path))
    return doc


def _read_weights(path: Path, spec: ModelSpec, sha256: str, where: str) -> dict[str, np.ndarray]:
    """The tensors of the safetensors file ``path``, checked against ``spec`` before use.

    Safetensors layout: an 8-byte little-endian header length N, N bytes of JSON
    ``{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {...}}``,
    then the raw buffers (offsets relative to their start). The file's size is bounded
    by the architecture before it is read, N by the file's size and
    :data:`MAX_HEADER_BYTES` before the header is parsed; names, shapes and dtype
    (F32) must match ``spec`` exactly, the buffers must tile the data section, and
    every value must be finite.
    """
    unreadable = f"model {where!r}: unreadable {WEIGHTS_FILE}"
    misfit = f"model {where!r} does not fit its architecture"
    data_bytes = 4 * param_count(spec)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise FileFormatError(f"{unreadable}: {exc.strerror or exc}") from None
    if size > 8 + MAX_HEADER_BYTES + data_bytes:
        raise FileFormatError(
            f"{misfit}: {WEIGHTS_FILE} has {size:,} bytes, more than "
            f"{param_count(spec):,} float32 parameters and a header need"
        )
    raw = _read_capped(path, 8 + MAX_HEADER_BYTES + data_bytes)
    if hashlib.sha256(raw).hexdigest() != sha256:
        raise FileFormatError(
            f"model {where!r}: {WEIGHTS_FILE} does not match model.json (corrupt or replaced)"
        )
    if len(raw) < 8:
        raise FileFormatError(f"{unreadable}: {len(raw)} bytes, shorter than its header length")
    (n,) = struct.unpack("<Q", raw[:8])
    if n > min(MAX_HEADER_BYTES, len(raw) - 8):
        raise FileFormatError(
            f"{unreadable}: header length {n:,} in a file of {len(raw):,} bytes "
            f"(at most {MAX_HEADER_BYTES:,})"
        )
    try:
        # A flat map: depth 3 suffices; more is hostile (and would recurse in repr).
        header = loads_json(raw[8 : 8 + n], WEIGHTS_FILE, max_depth=3)
    except FileFormatError:
        raise FileFormatError(f"{unreadable}: its header is not flat JSON") from None
    if not isinstance(header, dict):
        raise FileFormatError(f"{unreadable}: its header is not a JSON object")
    extra_meta = header.pop("__metadata__", {})
    if not isinstance(extra_meta, dict) or not all(isinstance(v, str) for v in extra_meta.values()):
        raise FileFormatError(f"{unreadable}: __metadata__ is not a string map")
    want = spec.tensor_shapes()
    missing, extra = sorted(set(want) - set(header)), sorted(set(header) - set(want))
    if missing or extra:
        raise FileFormatError(f"{misfit}: tensors missing {missing} / unexpected {extra}"[:300])
    spans = []
    for name, shape in want.items():
        info = header[name]
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise FileFormatError(f"{unreadable}: entry {name} is not dtype/shape/data_offsets")
        if info["dtype"] != "F32":
            raise FileFormatError(
                f"model {where!r}: tensor {name} is {info['dtype']!r:.20}, not finite float32"
            )
        got = info["shape"]
        if not (
            isinstance(got, list)
            and all(isinstance(s, int) and not isinstance(s, bool) for s in got)
            and tuple(got) == shape
        ):
            raise FileFormatError(
                f"{misfit}: tensor {name} has shape {got!r:.60}, expected {shape}"
            )
        offsets = info["data_offsets"]
        if not (
            isinstance(offsets, list)
            and len(offsets) == 2
            and all(isinstance(o, int) and not isinstance(o, bool) for o in offsets)
            and offsets[1] - offsets[0] == 4 * math.prod(shape)
        ):
            raise FileFormatError(f"{unreadable}: tensor {name} has bad data_offsets")
        spans.append((offsets[0], offsets[1], name))
    # The buffers must cover the data section exactly, in order, without overlap.
    end = 0
    for begin, stop, name in sorted(spans):
        if begin != end:
            raise FileFormatError(f"{unreadable}: tensor {name}'s buffer is misplaced")
        end = stop
    if end != len(raw) - 8 - n:
        raise FileFormatError(
            f"{unreadable}: data section of {len(raw) - 8 - n:,} bytes, the tensors need {end:,}"
        )
    base = 8 + n
    tensors = {}
    for begin, _, name in spans:
        count = math.prod(want[name])
        t = np.frombuffer(raw, "<f4", count, base + begin).reshape(want[name]).astype(np.float32)
        if not np.all(np.isfinite(t)):
            raise FileFormatError(f"model {where!r}: tensor {name} is not finite float32")
        tensors[name] = t
    return tensors


def load_model(path: str | Path) -> TrainedModel:
    """Read the model folder ``path``; FileFormatError (one line) for any problem.

    ``model.json`` is checked whole (:func:`read_meta`) before the weights file is
    sized from it; the weights are then checked against the architecture
    (:func:`_read_weights`) before any tensor is built. Nothing in either file is
    executed or unpickled.
    """
    folder = resolve_model(path)
    doc = read_meta(folder)
    where = str(folder)
    spec, x_norm, y_norm = _check_doc(doc)  # checked by read_meta: cannot raise here
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise FileFormatError(f"model {where!r} has no {WEIGHTS_FILE}")
    tensors = _read_weights(weights, spec, doc["weights_sha256"], where)
    keep = ("architecture", "normalizer", "format", "format_version", "weights_sha256")
    meta = {k: v for k, v in doc.items() if k not in keep}
    return TrainedModel(spec, tensors, x_norm, y_norm, meta)
