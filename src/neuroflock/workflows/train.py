"""Supervised training of a DNC from CMPC trajectories (paper Sec. III-C, IV; SPEC section 4).

Data: features ``(R, K, n, F)`` and labels (the CMPC's bounded accelerations)
``(R, K, n, d)`` of R closed-loop runs of K control steps with n agents; every agent's
view at every control step is one sample of one shared controller.

Procedure (:func:`fit`):

- **Split by run**: a seeded permutation of the runs puts ``val_fraction`` of them
  (at least one) in validation, so no state of a validation run is seen in training
  (consecutive control steps of one run are nearly identical: a per-sample split
  would leak).
- **Normalisers** (mean, std per feature, std floored at ``std_floor``) are fitted on
  the training runs only, for inputs and outputs, and stored with the model. The
  loss is the MSE of normalised outputs.
- **Optimiser**: Adam, lr 1e-4, betas (0.9, 0.999), eps 1e-8, batch 500 samples (the
  paper's; for the LSTM 500 // W windows of W steps).
  Optional, documented deviations: ``lr_schedule = "cosine"`` decays the lr over the
  epoch budget to 1% of its start, and a larger ``lr``.
- **One epoch is one jitted call**: the training data stay on the device; a seeded
  key (``fold_in(seed, epoch)``) shuffles them, and ``lax.scan`` runs every full
  minibatch (the ``S mod batch`` remainder is left out of that epoch, a different
  remainder each epoch). With ``epoch_steps`` an epoch is that many minibatches
  instead, drawn from the whole training set, and ``val_max`` bounds the validation
  samples: an epoch then costs the same on any amount of data, which keeps every
  DAgger retraining as cheap as the first one (docs/learning.md).
- **Stopping**: early stopping on the validation loss (``patience`` epochs without
  improvement; the best epoch's weights are kept), the epoch budget ``epochs`` and a
  wall-clock budget ``budget_minutes`` (cumulative over resumed sessions; default 15
  minutes for the DNN and 30 for the LSTM).
- **Checkpoint** every epoch, atomically, into ``OUT/checkpoint.safetensors`` (current
  and best params, optimiser state, history; a fingerprint of the config and data).
  A later call with the same fingerprint resumes; a different one is refused unless
  ``fresh``. Budgets and patience may change between sessions.

LSTM: sequences are each agent's K control steps; training samples are windows of W
(``window``) consecutive steps from the zero state, every output of the window in the
loss. An epoch covers ``J = (K - W + 1) // W`` non-overlapping windows per sequence on
a grid shifted by a random offset in [0, W), so the windows start at every phase.
At execution the LSTM runs statefully (its (h, c) carried, from zeros at k = 0); the
validation metrics include that stateful full-run error (``val_mse_stateful``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.io import atomic_path
from neuroflock.core.progress import progress_bar
from neuroflock.core.version import __version__, git_commit
from neuroflock.learning import models
from neuroflock.learning.features import hazard_distance
from neuroflock.learning.modelio import (
    ARCHS,
    ModelSpec,
    Normalizer,
    TrainedModel,
    param_count,
    save_model,
    seed_blocks,
)
from neuroflock.learning.tokens import fit_token_normalizer
from neuroflock.scenarios import get_scenario

CHECKPOINT_FILE = "checkpoint.safetensors"
CHECKPOINT_FORMAT = "neuroflock-train-checkpoint-v1"
SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (saved in ``model.json``)."""

    arch: str = "dnn"
    """``dnn``, ``lstm`` (the paper's) or ``set`` (neighbourhood tokens, issue #27)."""
    hidden: int = 0
    """Units per hidden layer; 0: the paper's (DNN 64, 3D DNN 84, LSTM 34)."""
    layers: int = 0
    """Hidden layers; 0: the paper's (DNN 5, LSTM 2)."""
    activation: str = ""
    """Hidden (DNN) or cell (LSTM) activation; empty: the paper's (sigmoid; 3D DNN relu)."""
    window: int = 16
    """LSTM training window W in control steps."""
    lr: float = 1e-4
    """Adam learning rate (the paper's 1e-4)."""
    lr_schedule: str = "constant"
    """``constant`` (the paper's) or ``cosine`` (decay over ``epochs`` to 1% of ``lr``)."""
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    batch: int = 500
    """Minibatch size in (state, action) samples (the paper's 500); the LSTM's minibatch
    is ``batch // window`` windows (500 // 16 = 31), the same samples per step."""
    epochs: int = 10_000
    """Epoch budget (the paper's 10,000)."""
    budget_minutes: float = 0.0
    """Wall-clock budget; 0: 15 minutes for the DNN, 30 for the LSTM."""
    patience: int = 100
    """Stop after this many epochs without a better validation loss."""
    val_fraction: float = 0.2
    """Fraction of the runs held out for validation (at least one run)."""
    seed: int = 0
    """Seed of the split, the initial weights and the shuffles."""
    std_floor: float = 1e-3
    """Floor under every normaliser std."""
    eval_chunk: int = 8192
    """Samples (windows) per chunk when evaluating the validation loss."""
    epoch_steps: int = 0
    """Optimiser steps per epoch, their minibatches drawn uniformly (with replacement)
    from the whole training set; 0: one pass over the training set. Set, an epoch costs
    the same however much data DAgger has gathered."""
    val_max: int = 0
    """At most this many validation samples (a seeded subset; LSTM: ``val_max // window``
    windows); 0: all of them. Bounds the cost of each epoch's validation pass."""
    hazard_weight: float = 0.0
    """Extra loss weight of samples nearer than ``hazard_radius`` to a hazard of the
    scenario (an obstacle, the predator: ``features.hazard_distance``): such a sample
    counts ``1 + hazard_weight`` times. 0: every sample counts once (the paper's)."""
    hazard_radius: float = 4.0
    """Distance to a hazard [length] under which ``hazard_weight`` applies."""
    tokens: int = 16
    """``set``: the most neighbour tokens K an agent sees (the data are re-encoded)."""
    radius: float = 10.0
    """``set``: sensing radius [length]; the 5 nearest are in view beyond it."""

    def budget_seconds(self) -> float:
        minutes = self.budget_minutes or (30.0 if self.arch == "lstm" else 15.0)
        return 60.0 * minutes

    def spec(self, inputs: int, outputs: int) -> ModelSpec:
        if self.arch == "set":
            return models.paper_spec(
                "set",
                inputs,
                outputs,
                hidden=self.hidden or None,
                layers=self.layers or None,
                activation=self.activation or None,
                tokens=self.tokens,
            )
        return models.paper_spec(
            self.arch,
            inputs,
            outputs,
            hidden=self.hidden or None,
            layers=self.layers or None,
            activation=self.activation or None,
            window=self.window,
        )


def check_train_config(cfg: TrainConfig) -> TrainConfig:
    """ConfigError (one line) for an out-of-range training config.

    Every number must be finite (``lr = inf`` would train nothing and save the initial
    weights), counts integers (not bools), and the seed non-negative (numpy seeds).
    """
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise ConfigError(f"{f.name} must be a number or a name, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{f.name} must be a finite number, got {value!r}")
    if cfg.arch not in ARCHS:
        known = f"{', '.join(ARCHS[:-1])} or {ARCHS[-1]}"
        raise ConfigError(f"arch must be {known}, got {cfg.arch!r}")
    if not 1 <= cfg.tokens <= 1024 or isinstance(cfg.tokens, float):
        raise ConfigError(f"tokens must be an integer in 1..1024, got {cfg.tokens}")
    if not 0 < cfg.radius <= 1e6:
        raise ConfigError(f"radius must be a number in (0, 1e6], got {cfg.radius}")
    if cfg.lr_schedule not in SCHEDULES:
        raise ConfigError(f"lr schedule must be one of {', '.join(SCHEDULES)}")
    if cfg.activation and cfg.activation not in ("sigmoid", "relu", "tanh"):
        raise ConfigError(f"activation must be sigmoid, relu or tanh, got {cfg.activation!r}")
    for name in ("batch", "epochs", "patience", "window", "eval_chunk"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if cfg.hazard_weight < 0 or not cfg.hazard_radius > 0:
        raise ConfigError(
            f"hazard weight must be >= 0 and hazard radius > 0, got {cfg.hazard_weight} "
            f"and {cfg.hazard_radius}"
        )
    for name in ("epoch_steps", "val_max"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{name} must be >= 0, got {getattr(cfg, name)}")
    if cfg.seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {cfg.seed}")
    if min(cfg.hidden, cfg.layers) < 0 or not cfg.lr > 0 or cfg.budget_minutes < 0:
        raise ConfigError("hidden, layers and budget must be >= 0 and lr > 0")
    if not 0 < cfg.val_fraction < 1:
        raise ConfigError(f"val_fraction must be in (0, 1), got {cfg.val_fraction}")
    return cfg


LATER_FIELDS = ("hazard_weight", "hazard_radius")
SET_FIELDS = ("tokens", "radius")
"""TrainConfig fields of the set arch only: left out of the DNN's and LSTM's identity."""
"""TrainConfig fields added after models were trained: left out of a config's identity
while hazard weighting is off, so those models' checkpoints, DAgger rounds and
``reproduce`` stages still resume."""


def config_identity(cfg: TrainConfig) -> dict[str, Any]:
    """The fields of ``cfg`` that name a training run (hashed by resumable jobs)."""
    fields = dataclasses.asdict(cfg)
    if not cfg.hazard_weight:
        for k in LATER_FIELDS:
            fields.pop(k)
    if cfg.arch != "set":
        for k in SET_FIELDS:
            fields.pop(k)
    return fields


def split_runs(runs: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint sorted run indices ``(train, val)``; validation gets at least one run."""
    if runs < 2:
        raise ConfigError(f"need at least 2 runs to split by run, got {runs}")
    perm = np.random.default_rng([seed, 1]).permutation(runs)
    n_val = min(runs - 1, max(1, round(val_fraction * runs)))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _take_runs(x: Any, idx: np.ndarray) -> np.ndarray:
    """Runs ``idx`` (sorted) of ``x (R, ...)`` as one float32 array.

    Reads contiguous ranges as slices: works for NumPy and for chunked stores (zarr)
    alike, and reads each stored chunk of runs once rather than once per run.
    """
    idx = np.asarray(idx, int)
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    parts = [np.asarray(x[int(r[0]) : int(r[-1]) + 1], np.float32) for r in np.split(idx, breaks)]
    return np.concatenate(parts)


def _windows(k: int, w: int) -> tuple[int, int]:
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
        j, offsets = _windows(sequence_len, w)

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
def _stateful(spec: ModelSpec) -> Callable:
    """Jitted LSTM over whole sequences ``(N, K, F)`` from the zero state."""
    return jax.jit(lambda p, x: models.apply_lstm(spec, p, x))


def _val_subset(total: int, cap: int, seed: int) -> np.ndarray | slice:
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


class _Evaluator:
    """Validation MSE per output component (normalised units) of fixed samples."""

    def __init__(self, spec: ModelSpec, x: np.ndarray, y: np.ndarray, chunk: int):
        self.fn = make_eval(spec)
        self.count = x.shape[0] * (x.shape[1] if spec.arch == "lstm" else 1)
        self.X = jnp.asarray(_chunked(x, chunk))
        self.Y = jnp.asarray(_chunked(y, chunk))
        self.M = jnp.asarray(_chunked(np.ones(x.shape[0], np.float32), chunk))

    def __call__(self, params: Any) -> np.ndarray:
        return np.asarray(self.fn(params, self.X, self.Y, self.M), np.float64) / self.count


SESSION_FIELDS = ("budget_minutes", "patience", "eval_chunk")
"""TrainConfig fields that may change between sessions of one resumable job."""


def _fingerprint(
    cfg: TrainConfig, spec: ModelSpec, shape: tuple, sample: np.ndarray, meta: dict
) -> str:
    # Budgets and patience may change on resume; the cosine schedule depends on epochs.
    fields = config_identity(cfg)
    for k in SESSION_FIELDS:
        fields.pop(k)
    if cfg.lr_schedule != "cosine":
        fields.pop("epochs")
    h = hashlib.sha256()
    h.update(json.dumps([fields, dataclasses.asdict(spec)], sort_keys=True).encode())
    # The data's location is not its identity: a moved dataset still resumes.
    # Nor is its fingerprint a new fact (it hashes the same bytes): models begun before
    # it was recorded still resume.
    meta = {k: v for k, v in meta.items() if k not in ("path", "fingerprint", "fingerprint_error")}
    h.update(json.dumps(_jsonable(meta), sort_keys=True, default=str).encode())
    h.update(str(shape).encode())
    h.update(np.ascontiguousarray(sample).tobytes())
    return h.hexdigest()[:16]


def provenance(meta: dict[str, Any], cfg: TrainConfig, wall_seconds: float) -> dict[str, Any]:
    """Where a model comes from, for its ``model.json``: the command line of the process
    that trained it, the git commit of the code (None outside a checkout), the dataset's
    fingerprint (``Dataset.fingerprint``) and seed(s), the training seed, and the
    training wall time in seconds (this fit; DAgger adds its rounds')."""
    blocks = seed_blocks(meta.get("seeds"))
    return {
        "command": shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "git_commit": git_commit(),
        "package_version": __version__,
        "dataset_fingerprint": meta.get("fingerprint"),
        # Why there is none (Dataset's fingerprint failed), else absent.
        **(
            {"dataset_fingerprint_error": str(meta["fingerprint_error"])}
            if meta.get("fingerprint_error")
            else {}
        ),
        "data_seed": sorted({int(b["seed"]) for b in blocks if isinstance(b, dict)}),
        "training_seeds": [int(cfg.seed)],
        "training_wall_seconds": round(wall_seconds, 2),
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def _save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    from safetensors.numpy import save

    tensors = {}
    for prefix in ("params", "best"):
        for k, v in models.to_tensors(state[prefix]).items():
            tensors[f"{prefix}/{k}"] = v
    for i, leaf in enumerate(jax.tree.leaves(state["opt_state"])):
        tensors[f"opt/{i}"] = np.array(leaf)  # (ascontiguousarray would make 0-d 1-d)
    info = {k: state[k] for k in ("fingerprint", "epoch", "best_epoch", "best_val", "elapsed")}
    info["history"] = state["history"]
    with atomic_path(path) as tmp:
        tmp.write_bytes(
            save(tensors, metadata={"format": CHECKPOINT_FORMAT, "info": json.dumps(info)})
        )


def _load_checkpoint(path: Path, spec: ModelSpec, opt_template: Any) -> dict[str, Any]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), "np") as fh:
            header = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118
        if header.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"format {header.get('format')!r}")
        info = json.loads(header["info"])
        out = dict(info)
        for prefix in ("params", "best"):
            flat = {k.split("/", 1)[1]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
            out[prefix] = models.from_tensors(spec, flat)
        leaves, treedef = jax.tree.flatten(opt_template)
        loaded = [tensors[f"opt/{i}"] for i in range(len(leaves))]
        for a, b in zip(leaves, loaded, strict=True):
            if np.shape(a) != np.shape(b):
                raise ValueError("optimiser state does not fit")
        out["opt_state"] = jax.tree.unflatten(treedef, [jnp.asarray(v) for v in loaded])
    except (SafetensorError, OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"cannot resume from {str(path)!r}: {exc}") from None
    return out


def _hazard_weights(
    x: np.ndarray, meta: dict[str, Any], cfg: TrainConfig, arch: str
) -> tuple[np.ndarray | None, float]:
    """Sample weights of raw training features ``x (R, K, n, F)`` and the fraction of
    samples near a hazard; ``(None, 0)`` while hazard weighting is off.

    Weights are laid out like the prepared labels less their last axis: DNN ``(R K n,)``,
    LSTM ``(R n, K)``. ConfigError when the scenario has no hazard to weight.
    """
    if not cfg.hazard_weight:
        return None, 0.0
    info = data_info(meta)
    scen = ((meta.get("config") or {}).get("scenario")) or {}
    scenario = get_scenario(info["scenario"], str(scen.get("module", "")))
    dist = hazard_distance(x, scenario, info["encoding"], info["neighbors"])
    if dist is None:
        raise ConfigError(
            f"hazard weighting needs a scenario with a hazard (obstacles, predator); "
            f"{scenario.name!r} has none"
        )
    near = dist < cfg.hazard_radius
    w = (1.0 + cfg.hazard_weight * near).astype(np.float32)
    w = w.reshape(-1) if arch != "lstm" else w.transpose(0, 2, 1).reshape(-1, w.shape[1])
    return w, round(float(near.mean()), 6)


def data_info(meta: dict[str, Any]) -> dict[str, Any]:
    """Scenario, plant and feature facts of a dataset's ``meta`` (with defaults)."""
    config = meta.get("config") or {}
    scen = config.get("scenario") or {}
    plant = config.get("plant") or {}
    return {
        "scenario": str(scen.get("name", meta.get("scenario", "basic"))),
        "dt": float(plant.get("dt", 0.1)),
        "eta": int(plant.get("eta", 3)),
        "vmax": float(plant.get("vmax", 2.0)),
        "amax": float(plant.get("amax", 1.5)),
        "encoding": str(meta.get("encoding", "relative")),
        "neighbors": int(meta.get("neighbors", 5)),
        "radius": float(meta.get("radius", 0.0)),
    }


def fit(
    features: Any,
    labels: Any,
    meta: dict[str, Any],
    cfg: TrainConfig = TrainConfig(),
    out: str | Path | None = None,
    *,
    progress: bool = True,
    fresh: bool = False,
    require_checkpoint: bool = False,
    init: TrainedModel | None = None,
    split: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrainedModel:
    """Train a DNC on ``features (R, K, n, F)`` -> ``labels (R, K, n, d)``.

    Args:
      features, labels: NumPy arrays (or array-likes indexable by run), float32.
      meta: the dataset's metadata: ``config`` (its RunConfig as a dict: scenario
        name, plant), ``seeds``, ``encoding``; recorded in the model.
      cfg: the training config.
      out: model folder: checkpoints every epoch, the final model at the end.
      progress: show a tqdm bar on stderr.
      fresh: discard a checkpoint in ``out`` made with another config or data.
      require_checkpoint: fail unless ``out`` holds a checkpoint to resume.
      init: start from this model's weights and normalisers (DAgger rounds).
      split: explicit ``(train_runs, val_runs)`` indices instead of the seeded split.
    Returns:
      The model with the best validation loss; also saved to ``out`` if given.
    """
    check_train_config(cfg)
    shape, lshape = tuple(np.shape(features)), tuple(np.shape(labels))
    if len(shape) != 4 or lshape[:3] != shape[:3] or len(lshape) != 4:
        raise ConfigError(
            f"features {shape} and labels {lshape} must be (R, K, n, F) / (R, K, n, d)"
        )
    runs, k_steps, agents, f = shape
    d = lshape[-1]
    info = data_info(meta)
    spec = init.spec if init is not None else cfg.spec(f, d)
    if (spec.arch == "set") != (info["encoding"] == "tokens") or (
        spec.arch == "set" and (info["neighbors"], info["radius"]) != (cfg.tokens, cfg.radius)
    ):
        raise ConfigError(
            f"a {spec.arch} model cannot train on {info['encoding']} features with "
            f"{info['neighbors']} neighbours (set: tokens encoding of --tokens, --radius)"
        )
    if split is None:
        train_idx, val_idx = split_runs(runs, cfg.val_fraction, cfg.seed)
    else:
        train_idx, val_idx = (np.sort(np.asarray(s, int)) for s in split)
        if np.intersect1d(train_idx, val_idx).size or not (train_idx.size and val_idx.size):
            raise ConfigError("train and validation runs must be disjoint and non-empty")
    xt, yt = _take_runs(features, train_idx), _take_runs(labels, train_idx)
    xv, yv = _take_runs(features, val_idx), _take_runs(labels, val_idx)
    if init is not None:
        x_norm, y_norm = init.x_norm, init.y_norm
    elif spec.arch == "set":
        # One mean and std per token value, shared by every slot: the set stays a set.
        x_norm = fit_token_normalizer(xt, spec.tokens, d, cfg.std_floor)
        y_norm = Normalizer.fit(yt, cfg.std_floor)
    else:
        x_norm = Normalizer.fit(xt, cfg.std_floor)
        y_norm = Normalizer.fit(yt, cfg.std_floor)

    def prepare(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # One float32 buffer per array, divided in place: a DAgger aggregate is 0.7 GB, and
        # each extra temporary cost seconds of page faults per round (a round of the
        # obstacle DNN grew from 15 s to 40 s over 36 rounds with three of them).
        xn = np.subtract(x, x_norm.mean, dtype=np.float32)
        xn /= x_norm.std
        yn = np.subtract(y, y_norm.mean, dtype=np.float32)
        yn /= y_norm.std
        if spec.arch != "lstm":
            return xn.reshape(-1, f), yn.reshape(-1, d)
        # (R, K, n, .) -> one sequence per (run, agent): (R n, K, .)
        return (
            xn.transpose(0, 2, 1, 3).reshape(-1, k_steps, f),
            yn.transpose(0, 2, 1, 3).reshape(-1, k_steps, d),
        )

    Xt, Yt = prepare(xt, yt)
    Xv, Yv = prepare(xv, yv)
    weights, hazard_fraction = _hazard_weights(xt, meta, cfg, spec.arch)
    if spec.arch == "lstm":
        j, _ = _windows(k_steps, spec.window)
        w = spec.window
        Xw = np.stack([Xv[:, i * w : (i + 1) * w] for i in range(j)], 1).reshape(-1, w, f)
        Yw = np.stack([Yv[:, i * w : (i + 1) * w] for i in range(j)], 1).reshape(-1, w, d)
        keep = _val_subset(Xw.shape[0], cfg.val_max // w if cfg.val_max else 0, cfg.seed)
        evaluate = _Evaluator(spec, Xw[keep], Yw[keep], max(1, cfg.eval_chunk // w))
        units = Xt.shape[0] * j
    else:
        keep = _val_subset(Xv.shape[0], cfg.val_max, cfg.seed)
        evaluate = _Evaluator(spec, Xv[keep], Yv[keep], cfg.eval_chunk)
        units = Xt.shape[0]
    # Minibatch in samples for the DNN, in windows for the LSTM (same samples per step):
    # 500 windows of 16 per step gave the LSTM 16x fewer updates per epoch than the DNN,
    # and it underfitted within its budget.
    per_step = max(1, cfg.batch // spec.window) if spec.arch == "lstm" else cfg.batch
    steps_per_epoch = cfg.epoch_steps or max(1, units // min(per_step, units))

    decay = cfg.epochs * steps_per_epoch if cfg.lr_schedule == "cosine" else 0
    opt = Adam(cfg.lr, cfg.b1, cfg.b2, cfg.eps, decay)
    tx = opt.transform()
    params = (
        models.from_tensors(spec, init.tensors)
        if init is not None
        else models.init_params(spec, cfg.seed)
    )
    opt_state = tx.init(params)
    fingerprint = _fingerprint(cfg, spec, shape, xt[:, :2], meta)
    state: dict[str, Any] = {
        "fingerprint": fingerprint,
        "epoch": 0,
        "best_epoch": 0,
        "best_val": math.inf,
        "elapsed": 0.0,
        "history": [],
        "params": params,
        "best": params,
        "opt_state": opt_state,
    }
    ckpt = Path(out) / CHECKPOINT_FILE if out is not None else None
    if ckpt is not None and ckpt.is_file() and not fresh:
        loaded = _load_checkpoint(ckpt, spec, opt_state)
        if loaded["fingerprint"] != fingerprint:
            raise ConfigError(
                f"{str(ckpt)!r} was made with another training config or dataset; "
                "use another --out or --fresh to discard it"
            )
        state.update(loaded)
    elif require_checkpoint:
        raise ConfigError(f"--resume: no checkpoint in {str(out)!r}")

    epoch_fn = make_epoch(
        spec, opt, per_step, k_steps if spec.arch == "lstm" else 0, cfg.epoch_steps
    )
    X, Y = jnp.asarray(Xt), jnp.asarray(Yt)
    W = None if weights is None else jnp.asarray(weights)
    key = jax.random.key(cfg.seed)
    budget = cfg.budget_seconds()
    stopped = "epochs"

    bar = progress_bar(
        total=cfg.epochs,
        initial=state["epoch"],
        desc=f"train {spec.arch}",
        unit="epoch",
        file=sys.stderr,
        disable=not progress,
    )
    start = time.perf_counter() - state["elapsed"]
    with bar:
        while True:
            e = state["epoch"]
            if e >= cfg.epochs:
                stopped = "epochs"
                break
            if e - state["best_epoch"] >= cfg.patience and state["history"]:
                stopped = "patience"
                break
            if time.perf_counter() - start >= budget:
                stopped = "budget"
                break
            p, o, train_loss = epoch_fn(
                state["params"], state["opt_state"], jax.random.fold_in(key, e), X, Y, W
            )
            val = float(np.mean(evaluate(p)))
            train_loss = float(train_loss)
            if not math.isfinite(train_loss):
                stopped = "diverged"
                break
            state.update(params=p, opt_state=o, epoch=e + 1)
            if val < state["best_val"]:
                state.update(best=p, best_val=val, best_epoch=e + 1)
            state["elapsed"] = time.perf_counter() - start
            state["history"].append([e + 1, train_loss, val, round(state["elapsed"], 3)])
            if ckpt is not None:
                _save_checkpoint(ckpt, state)
            bar.update(1)
            bar.set_postfix(
                train=f"{train_loss:.4g}", val=f"{val:.4g}", best=f"{state['best_val']:.4g}"
            )

    best = state["best"]
    per_comp = evaluate(best)
    history = state["history"]
    metrics: dict[str, Any] = {
        "stopped": stopped,
        "epochs": state["epoch"],
        "best_epoch": state["best_epoch"],
        "train_loss": history[-1][1] if history else None,
        "val_loss": float(np.mean(per_comp)),
        "val_mse": float(np.mean(per_comp * y_norm.std.astype(np.float64) ** 2)),
        "wall_seconds": round(state["elapsed"], 2),
        "seconds_per_epoch": round(state["elapsed"] / max(1, len(history)), 4),
        "steps_per_epoch": steps_per_epoch,
        "optimizer_steps": steps_per_epoch * len(history),
        "train_samples": int(xt.shape[0] * k_steps * agents),
        "val_samples": int(xv.shape[0] * k_steps * agents),
        **({"hazard_fraction": hazard_fraction} if weights is not None else {}),
        "device": str(jax.devices()[0].platform),
        "jax": jax.__version__,
    }
    if spec.arch == "lstm":
        # Stateful execution over whole runs, as the controller runs it (on at most
        # val_max samples' worth of sequences, so its cost is bounded too).
        seqs = _val_subset(Xv.shape[0], -(-cfg.val_max // k_steps) if cfg.val_max else 0, cfg.seed)
        ys = _stateful(spec)(best, jnp.asarray(Xv[seqs]))
        err = (np.asarray(ys) - Yv[seqs]) ** 2
        metrics["val_mse_stateful"] = float(np.mean(err.mean(axis=(0, 1)) * y_norm.std**2))
    model = TrainedModel(
        spec,
        models.to_tensors(best),
        x_norm,
        y_norm,
        {
            "features": {
                "encoding": info["encoding"],
                "neighbors": info["neighbors"],
                "size": f,
                **({"radius": info["radius"]} if info["encoding"] == "tokens" else {}),
            },
            "scenario": {"name": info["scenario"], "dim": d},
            "plant": {k: info[k] for k in ("dt", "eta", "vmax", "amax")},
            "data": {
                "path": str(meta.get("path", "")),
                "seeds": _jsonable(meta.get("seeds", [])),
                "runs": runs,
                "control_steps": k_steps,
                "agents": agents,
                "train_runs": train_idx.tolist(),
                "val_runs": val_idx.tolist(),
                **({"dagger_rounds": meta["dagger_rounds"]} if "dagger_rounds" in meta else {}),
            },
            "training": {**dataclasses.asdict(cfg), "parameters": param_count(spec)},
            "provenance": provenance(meta, cfg, float(metrics["wall_seconds"])),
            "metrics": metrics,
            "history": history,
        },
    )
    if out is not None:
        save_model(out, model)
    return model
