"""A trained model on disk: a folder with ``weights.safetensors`` and ``model.json``.

NumPy only (no JAX, no flax), so the deployment path
(:mod:`neuroflock.learning.numpy_infer`) can load a model without the training stack.

Layout of ``MODEL/``:

- ``weights.safetensors``: the network's tensors, float32, named by their path in the
  flax module (``hidden.0.kernel``, ``cells.1.recurrent_kernel``, ``head.bias``, ...).
  Safetensors is a flat header plus raw buffers: reading it executes no code.
- ``model.json``: ``format`` (:data:`MODEL_FORMAT`) and ``format_version``
  (:data:`MODEL_VERSION`), the package version, ``architecture`` (arch, inputs,
  outputs, hidden, layers, activation, window, parameter count; a message-passing
  model, arch ``message``, has the fields of
  :class:`~neuroflock.learning.modelspec.MessageSpec` instead, and its parameter count
  must be the one they imply), ``normalizer``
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
nesting bounded and the whole document checked against the schema
(:func:`~neuroflock.learning.modelcheck.check_meta`:
types, finite numbers in range, known names, sizes bounded so the implied parameter
count stays under :data:`MAX_PARAMETERS`) before any number in it sizes anything;
the weights file is bounded by that architecture before it is read and its header
checked against it (names, shapes, F32, buffer offsets) before a tensor is built.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.core.io import atomic_path, loads_json, write_json
from neuroflock.core.version import __version__
from neuroflock.learning.catalogue import canonical
from neuroflock.learning.modelcheck import check_meta, check_model, parse_meta
from neuroflock.learning.modelspec import (
    ACTIVATIONS,
    ARCHS,
    DIMS,
    ENCODINGS,
    GEO_EPS,
    MAX_HEADER_BYTES,
    MAX_JSON_DEPTH,
    MAX_MAGNITUDE,
    MAX_META_BYTES,
    MESSAGE_ARCH,
    META_FILE,
    MODEL_FORMAT,
    MODEL_VERSION,
    PAPER_ARCHS,
    PHI_INPUTS,
    WEIGHTS_FILE,
    MessageSpec,
    ModelSpec,
    Normalizer,
    TrainedModel,
    check_tensors,
    param_count,
    seed_blocks,
)

__all__ = [
    "ACTIVATIONS",
    "ARCHS",
    "DIMS",
    "ENCODINGS",
    "GEO_EPS",
    "MAX_HEADER_BYTES",
    "MAX_MAGNITUDE",
    "MESSAGE_ARCH",
    "META_FILE",
    "MODEL_FORMAT",
    "MODEL_VERSION",
    "PAPER_ARCHS",
    "PHI_INPUTS",
    "WEIGHTS_FILE",
    "MessageSpec",
    "ModelSpec",
    "Normalizer",
    "TrainedModel",
    "check_meta",
    "check_model",
    "check_tensors",
    "param_count",
    "seed_blocks",
]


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
    arch = {"arch": model.spec.arch, **asdict(model.spec)}  # a MessageSpec's is a property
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
        # A retired name (catalogue.ALIASES) resolves to the model's name now.
        shipped = shipped_models().get(canonical(text))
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
    spec, x_norm, y_norm = parse_meta(doc)  # checked by read_meta: cannot raise here
    weights = folder / WEIGHTS_FILE
    if not weights.is_file():
        raise FileFormatError(f"model {where!r} has no {WEIGHTS_FILE}")
    tensors = _read_weights(weights, spec, doc["weights_sha256"], where)
    keep = ("architecture", "normalizer", "format", "format_version", "weights_sha256")
    meta = {k: v for k, v in doc.items() if k not in keep}
    return TrainedModel(spec, tensors, x_norm, y_norm, meta)
