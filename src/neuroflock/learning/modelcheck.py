"""The ``model.json`` schema: its sections as config dataclasses, read and checked by the
package's one validation mechanism (:mod:`neuroflock.core.fields`: types, ranges,
allowed values, unknown keys), then the few rules that tie sections together.

A hostile or damaged file is refused in microseconds with the name of its first bad
field, never with an allocation, a RecursionError or a ValueError from deep inside JAX:
the limits below (:data:`~neuroflock.learning.modelspec.MAX_INPUTS`, ...) bound every
size before anything is sized from the file.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.fields import from_dict, setting, show
from neuroflock.learning.modelspec import (
    ACTIVATIONS,
    DIMS,
    ENCODINGS,
    F32_MAX,
    FILE_ARCHS,
    MAX_ETA,
    MAX_HIDDEN,
    MAX_INPUTS,
    MAX_LAYERS,
    MAX_MAGNITUDE,
    MAX_NEIGHBORS,
    MAX_PARAMETERS,
    MAX_WINDOW,
    MESSAGE_ARCH,
    META_FILE,
    MODEL_FORMAT,
    MODEL_VERSION,
    PHI_INPUTS,
    MessageSpec,
    ModelSpec,
    Normalizer,
    TrainedModel,
    check_tensors,
    param_count,
    seed_blocks,
)


@dataclass(frozen=True)
class ArchitectureDoc:
    """``architecture``: the network's shape (:class:`ModelSpec`) and its size."""

    arch: str = setting(choices=FILE_ARCHS)
    inputs: int = setting(ge=1, le=MAX_INPUTS)
    outputs: int = setting(ge=min(DIMS), le=max(DIMS))
    hidden: int = setting(ge=1, le=MAX_HIDDEN)
    layers: int = setting(ge=1, le=MAX_LAYERS)
    activation: str = setting(choices=ACTIVATIONS)
    window: int = setting(0, ge=0, le=MAX_WINDOW)
    tokens: int = setting(0, ge=0, le=MAX_NEIGHBORS)
    phi_inputs: str = setting("pv", choices=PHI_INPUTS)
    hazard_tokens: int = setting(0, ge=0, le=MAX_NEIGHBORS)
    parameters: int = setting(0, ge=0)
    """Informational: the weights file is checked against the shapes."""


MAX_ROUNDS = 64
"""Most message rounds per control step a message model file may state."""


@dataclass(frozen=True)
class MessageArchDoc:
    """``architecture`` of a message-passing model (:class:`MessageSpec`); its
    ``parameters`` must equal the count the other fields imply."""

    arch: str = setting(choices=(MESSAGE_ARCH,))
    inputs: int = setting(ge=1, le=MAX_INPUTS)
    outputs: int = setting(ge=min(DIMS), le=max(DIMS))
    tokens: int = setting(ge=1, le=MAX_NEIGHBORS)
    hidden: int = setting(ge=1, le=MAX_HIDDEN)
    layers: int = setting(ge=1, le=MAX_LAYERS)
    rounds: int = setting(ge=0, le=MAX_ROUNDS)
    width: int = setting(ge=1, le=MAX_HIDDEN)
    carry: bool = setting()
    activation: str = setting(choices=("relu",))
    """The pools assume non-negative activations: ReLU only."""
    parameters: int = setting(ge=0)
    hazard_tokens: int = setting(0, ge=0, le=MAX_NEIGHBORS)
    phi_inputs: str = setting("pv", choices=PHI_INPUTS)


@dataclass(frozen=True)
class MessagesDoc:
    """``messages`` of a message model, its cost on the wire: per control step an agent
    broadcasts ``rounds`` messages of ``width`` float32 values, ``bytes_per_step``
    (``4 width rounds``) bytes; checked against the architecture."""

    rounds: int = setting(ge=0, le=MAX_ROUNDS)
    width: int = setting(ge=1, le=MAX_HIDDEN)
    bytes_per_step: int = setting(ge=0)
    dtype: str = setting("float32", choices=("float32",))


@dataclass(frozen=True)
class NormDoc:
    """One normaliser: per-feature mean and std (float32-finite, std > 0), std floor."""

    mean: tuple[float, ...] = setting()
    std: tuple[float, ...] = setting()
    floor: float = setting(0.0, ge=0, le=MAX_MAGNITUDE)


@dataclass(frozen=True)
class NormalizerDoc:
    inputs: NormDoc = setting()
    outputs: NormDoc = setting()


@dataclass(frozen=True)
class FeaturesDoc:
    encoding: str = setting(choices=ENCODINGS)
    neighbors: int = setting(ge=0, le=MAX_NEIGHBORS)
    size: int = setting(ge=1, le=MAX_INPUTS)
    radius: float = setting(0.0, ge=0, le=MAX_MAGNITUDE)
    """Sensing radius of token features (> 0 for a set model)."""


@dataclass(frozen=True)
class ScenarioDoc:
    name: str = setting()
    dim: int = setting(ge=min(DIMS), le=max(DIMS))


@dataclass(frozen=True)
class PlantDoc:
    dt: float = setting(gt=0, le=MAX_MAGNITUDE)
    eta: int = setting(ge=1, le=MAX_ETA)
    vmax: float = setting(gt=0, le=MAX_MAGNITUDE)
    amax: float = setting(gt=0, le=MAX_MAGNITUDE)


@dataclass(frozen=True)
class SeedBlock:
    """Runs ``runs`` of seed ``seed`` (one dataset; DAgger adds blocks)."""

    seed: int = setting(ge=0)
    runs: tuple[int, ...] = setting()
    rule: str = ""
    """How a run's initial state is drawn from (seed, run), in words."""


@dataclass(frozen=True)
class DataDoc:
    """``data``: what the model was trained on, and the data's identity."""

    path: str = ""
    seeds: Any = None
    """One :class:`SeedBlock` or a list of them (checked apart)."""
    runs: int = setting(0, ge=0)
    control_steps: int = setting(0, ge=0)
    agents: int = setting(0, ge=0)
    train_runs: tuple[int, ...] = ()
    val_runs: tuple[int, ...] = ()
    dagger_rounds: int = setting(0, ge=0)
    fingerprint: str = ""
    """The dataset's fingerprint (``Dataset.fingerprint``); empty: not recorded."""
    generate: dict[str, Any] | None = None
    """The run config that generated the data (``neuroflock generate``)."""


@dataclass(frozen=True)
class ModelDoc:
    """The whole of ``model.json``."""

    format: str = setting()
    format_version: int = setting()
    architecture: ArchitectureDoc = setting()
    normalizer: NormalizerDoc = setting()
    features: FeaturesDoc = setting()
    scenario: ScenarioDoc = setting()
    plant: PlantDoc = setting()
    weights_sha256: str = setting()
    package_version: str = ""
    data: DataDoc | None = None
    recipe: dict[str, Any] | None = None
    """The training recipe (``workflows.train.recipe.Recipe``), checked where it is used."""
    training: dict[str, Any] | None = None
    metrics: dict[str, Any] | None = None
    history: list[Any] | None = None
    dagger: list[Any] | None = None
    dagger_perturb: dict[str, Any] | None = None
    provenance: dict[str, Any] | None = None
    held_out: dict[str, Any] | None = None


@dataclass(frozen=True)
class MessageModelDoc(ModelDoc):
    """``model.json`` of a message-passing model: :class:`ModelDoc` with its own
    ``architecture``."""

    architecture: MessageArchDoc = setting()
    messages: MessagesDoc | None = None


def _bad(path: str, problem: str) -> ConfigError:
    return ConfigError(f"{path} {problem}")


def _vector(values: tuple[float, ...], path: str, size: int, positive: bool) -> np.ndarray:
    """A normaliser vector as float32 ``(size,)``: finite in float32 (1e39 is not), and
    > 0 in float32 if ``positive`` (1e-50 is 0 there: a division by zero later)."""
    if len(values) != size:
        raise _bad(path, f"must be a list of {size} numbers, got {len(values)} entries")
    for i, v in enumerate(values):
        if not abs(v) <= F32_MAX:
            raise _bad(f"{path}[{i}]", f"must be a finite float32 number, got {show(v)}")
    out = np.asarray(values, np.float32)
    if positive and not np.all(out > 0):
        raise _bad(path, "must hold numbers > 0 (in float32)")
    return out


def _spec(a: ArchitectureDoc) -> ModelSpec:
    """The architecture's spec, after the rules that tie its fields together."""
    if a.arch == "lstm" and a.window < 1:
        raise _bad("architecture.window", f"must be >= 1 for an lstm model, got {a.window}")
    if (a.arch == "set") != (a.tokens > 0):
        raise _bad(
            "architecture.tokens", f"must be >= 1 for a set model and 0 otherwise, got {a.tokens}"
        )
    if a.arch != "set" and a.hazard_tokens:
        raise _bad("architecture.hazard_tokens", "is set, but only a set model has them")
    if a.arch != "set" and a.phi_inputs != "pv":
        raise _bad("architecture.phi_inputs", "is set, but only a set model has phi")
    if a.arch == "set" and a.inputs <= (a.tokens + a.hazard_tokens) * (1 + 2 * a.outputs):
        raise _bad("architecture.inputs", f"is {a.inputs}: the tokens leave no context")
    fields = {k: v for k, v in asdict(a).items() if k != "parameters"}
    spec = ModelSpec(**fields)
    _check_cap(param_count(spec))
    return spec


def _check_cap(count: int) -> None:
    """A model file whose architecture implies more parameters than the loader accepts
    is refused before anything is allocated."""
    if count > MAX_PARAMETERS:
        raise _bad(
            "architecture",
            f"implies {count:,} parameters, more than the {MAX_PARAMETERS:,} this loader accepts",
        )


def _message_spec(a: MessageArchDoc) -> MessageSpec:
    """A message model's spec; its stated parameter count must be the implied one."""
    if a.inputs <= (a.tokens + a.hazard_tokens) * (1 + 2 * a.outputs):
        raise _bad("architecture.inputs", f"is {a.inputs}: the tokens leave no context")
    fields = {k: v for k, v in asdict(a).items() if k not in ("arch", "parameters")}
    spec = MessageSpec(**fields)
    count = param_count(spec)
    _check_cap(count)
    if a.parameters != count:
        raise _bad("architecture.parameters", f"is {a.parameters:,}, the spec implies {count:,}")
    return spec


def _check_messages(m: MessagesDoc, spec: MessageSpec) -> None:
    """The ``messages`` entry must state what the architecture sends."""
    for key, want in (
        ("rounds", spec.rounds),
        ("width", spec.width),
        ("bytes_per_step", spec.bytes_per_step),
    ):
        if getattr(m, key) != want:
            raise _bad(f"messages.{key}", f"is {getattr(m, key)}, the architecture's is {want}")


def _consistent(d: ModelDoc) -> tuple[ModelSpec | MessageSpec, Normalizer, Normalizer]:
    """The rules across sections; returns the spec and the two normalisers."""
    a = d.architecture
    spec = _message_spec(a) if isinstance(a, MessageArchDoc) else _spec(a)
    norms = []
    for key, size in (("inputs", spec.inputs), ("outputs", spec.outputs)):
        n: NormDoc = getattr(d.normalizer, key)
        mean = _vector(n.mean, f"normalizer.{key}.mean", size, positive=False)
        std = _vector(n.std, f"normalizer.{key}.std", size, positive=True)
        norms.append(Normalizer(mean, std, n.floor))
    if isinstance(d, MessageModelDoc) and d.messages is not None:
        _check_messages(d.messages, spec)
    f = d.features
    tokens = spec.arch in ("set", MESSAGE_ARCH)
    if (f.encoding == "tokens") != tokens:
        raise _bad("features.encoding", f"is {f.encoding!r}, which a {spec.arch} model cannot take")
    if tokens and f.neighbors != spec.tokens:
        raise _bad("features.neighbors", f"is {f.neighbors}, but the network takes {spec.tokens}")
    if tokens and not f.radius > 0:
        raise _bad("features.radius", f"must be > 0 for a set model, got {f.radius!r}")
    if f.size != spec.inputs:
        raise _bad("features.size", f"is {f.size}, but the network takes {spec.inputs} inputs")
    if not 0 < len(d.scenario.name) <= 200:
        raise _bad("scenario.name", "must be a non-empty string of at most 200 characters")
    if d.scenario.dim != spec.outputs:
        raise _bad("scenario.dim", f"is {d.scenario.dim}, but the network has {spec.outputs}")
    if d.data is not None and d.data.seeds:
        blocks = d.data.seeds
        if isinstance(blocks, dict):
            from_dict(SeedBlock, blocks, "data.seeds", check=True)
        elif isinstance(blocks, list):
            for i, block in enumerate(seed_blocks(blocks)):
                from_dict(SeedBlock, block, f"data.seeds[{i}]", check=True)
        else:
            raise _bad("data.seeds", f"must be a table or a list of tables, got {show(blocks)}")
    sha = d.weights_sha256
    if not (len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise _bad("weights_sha256", "must be 64 lowercase hex digits")
    return spec, norms[0], norms[1]


def _doc_class(doc: Any) -> type[ModelDoc]:
    """:class:`MessageModelDoc` for a document whose architecture names the message
    arch, else :class:`ModelDoc`."""
    a = doc.get("architecture") if isinstance(doc, dict) else None
    return MessageModelDoc if isinstance(a, dict) and a.get("arch") == MESSAGE_ARCH else ModelDoc


def parse_meta(doc: Any) -> tuple[ModelSpec | MessageSpec, Normalizer, Normalizer]:
    """Check a parsed ``model.json`` (format and version checked by the caller);
    ConfigError naming the first bad field."""
    return _consistent(from_dict(_doc_class(doc), doc, check=True))


def check_meta(doc: Any, where: str = META_FILE) -> ModelSpec | MessageSpec:
    """Check a parsed ``model.json``; returns its :class:`ModelSpec`.

    Checked: format and version; every section's fields (:class:`ModelDoc`: types,
    ranges, allowed values, no unknown key); then the rules across them (tokens of a
    set model, feature size = inputs, dim = outputs, normalisers of the network's
    sizes finite in float32, the implied parameter count within
    :data:`MAX_PARAMETERS`, the weights' SHA-256). ``where`` names the file in the
    FileFormatError (one line: ``'FILE': FIELD PROBLEM``).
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
        spec, _, _ = parse_meta(doc)
    except ConfigError as exc:
        raise FileFormatError(f"{where!r}: {exc}") from None
    return spec


def _arch_doc(spec: ModelSpec | MessageSpec) -> dict[str, Any]:
    """The ``architecture`` section of ``spec`` (a message model's with its count)."""
    if isinstance(spec, MessageSpec):
        return {"arch": MESSAGE_ARCH, **asdict(spec), "parameters": param_count(spec)}
    return asdict(spec)


def check_model(model: TrainedModel) -> None:
    """ValueError (one line, naming the field) unless the in-memory ``model`` is sound.

    The checks of :func:`check_meta` on the document ``save_model`` would write, plus
    finite float32 tensors of exactly the architecture's names and shapes. For code
    that builds or edits a :class:`TrainedModel` in memory (the ONNX export).
    """
    doc = {
        "format": MODEL_FORMAT,
        "format_version": MODEL_VERSION,
        **model.meta,
        "architecture": _arch_doc(model.spec),
        "normalizer": {"inputs": model.x_norm.to_json(), "outputs": model.y_norm.to_json()},
        "weights_sha256": "0" * 64,
    }
    try:
        spec, _, _ = parse_meta(doc)
    except ConfigError as exc:
        raise ValueError(f"field {exc}") from None
    if spec != model.spec:  # defensive: the spec is rebuilt from the same fields
        raise ValueError(f"architecture {spec} differs from the model's {model.spec}")
    check_tensors(model.spec, model.tensors)
    for name, t in model.tensors.items():
        if np.asarray(t).dtype != np.float32 or not np.all(np.isfinite(t)):
            raise ValueError(f"tensor {name} is not finite float32")
