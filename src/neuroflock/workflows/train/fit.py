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
  wall-clock budget ``budget_minutes`` (cumulative over resumed runs; default 15
  minutes for the DNN and 30 for the LSTM).
- **Checkpoint** every epoch, atomically, into ``OUT/checkpoint.safetensors`` (current
  and best params, optimiser state, history; a fingerprint of the config and data).
  A later call with the same fingerprint resumes; a different one is refused unless
  ``fresh``. Budgets and patience may change between resumed runs.

LSTM: sequences are each agent's K control steps; training samples are windows of W
(``window``) consecutive steps from the zero state, every output of the window in the
loss. An epoch covers ``J = (K - W + 1) // W`` non-overlapping windows per sequence on
a grid shifted by a random offset in [0, W), so the windows start at every phase.
At execution the LSTM runs statefully (its (h, c) carried, from zeros at k = 0); the
validation metrics include that stateful full-run error (``val_mse_stateful``).

"""

from __future__ import annotations

import dataclasses
import math
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.core.errors import ConfigError
from neuroflock.core.progress import progress_bar
from neuroflock.core.version import __version__, git_commit
from neuroflock.learning import models
from neuroflock.learning.features import hazard_distance, neighbour_distance
from neuroflock.learning.modelio import (
    ModelSpec,
    Normalizer,
    TrainedModel,
    param_count,
    save_model,
    seed_blocks,
)
from neuroflock.learning.tokens import fit_token_normalizer, hazard_tokens
from neuroflock.scenarios import get_scenario
from neuroflock.workflows.train.checkpoint import (
    CHECKPOINT_FILE,
    jsonable,
    load_checkpoint,
    run_fingerprint,
    save_checkpoint,
)
from neuroflock.workflows.train.config import TrainConfig, check_train_config
from neuroflock.workflows.train.epoch import (
    Adam,
    Evaluator,
    make_epoch,
    stateful,
    val_subset,
    windows,
)

DEFAULT_CONFIG = TrainConfig()
"""The paper's training settings (TrainConfig is frozen: one instance serves every call)."""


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


def _hazard_weights(
    x: np.ndarray, meta: dict[str, Any], cfg: TrainConfig, arch: str
) -> tuple[np.ndarray | None, float]:
    """Sample weights of raw training features ``x (R, K, n, F)`` and the fraction of
    samples weighted up; ``(None, 0)`` while hazard and pair weighting are off.

    A sample nearer than ``hazard_radius`` to a hazard counts ``1 + hazard_weight``
    times, one whose nearest neighbour is nearer than ``pair_radius`` ``1 +
    pair_weight`` times, one that is both ``1 + hazard_weight + pair_weight`` times.
    Weights are laid out like the prepared labels less their last axis: DNN ``(R K n,)``,
    LSTM ``(R n, K)``. ConfigError when hazard weighting is asked of a scenario with no
    hazard.
    """
    if not (cfg.hazard_weight or cfg.pair_weight):
        return None, 0.0
    info = data_info(meta)
    scen = ((meta.get("config") or {}).get("scenario")) or {}
    scenario = get_scenario(info["scenario"], str(scen.get("module", "")))
    w = np.ones(x.shape[:-1], np.float32)
    up = np.zeros(x.shape[:-1], bool)
    if cfg.hazard_weight:
        dist = hazard_distance(x, scenario, info["encoding"], info["neighbors"])
        if dist is None:
            raise ConfigError(
                f"hazard weighting needs a scenario with a hazard (obstacles, predator); "
                f"{scenario.name!r} has none"
            )
        near = dist < cfg.hazard_radius
        w += np.float32(cfg.hazard_weight) * near
        up |= near
    if cfg.pair_weight:
        near = neighbour_distance(x, scenario, info["encoding"], info["neighbors"])
        near = near < cfg.pair_radius
        w += np.float32(cfg.pair_weight) * near
        up |= near
    w = w.reshape(-1) if arch != "lstm" else w.transpose(0, 2, 1).reshape(-1, w.shape[1])
    return w, round(float(up.mean()), 6)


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
    cfg: TrainConfig = DEFAULT_CONFIG,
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
    shape = _check_shapes(features, labels)
    runs, k_steps, _, f = shape
    d = tuple(np.shape(labels))[-1]
    info = data_info(meta)
    spec = init.spec if init is not None else cfg.spec(f, d, _hazards(cfg, meta))
    _check_encoding(spec, info, cfg)
    train_idx, val_idx = _split(runs, cfg, split)
    xt, yt = _take_runs(features, train_idx), _take_runs(labels, train_idx)
    xv, yv = _take_runs(features, val_idx), _take_runs(labels, val_idx)
    x_norm, y_norm = _normalizers(xt, yt, spec, cfg, init)
    Xt, Yt = _normalized(xt, yt, x_norm, y_norm, spec)
    Xv, Yv = _normalized(xv, yv, x_norm, y_norm, spec)
    weights, hazard_fraction = _hazard_weights(xt, meta, cfg, spec.arch)
    evaluate, units = _validation(spec, cfg, Xt, Xv, Yv)
    # Minibatch in samples for the DNN, in windows for the LSTM (same samples per step):
    # 500 windows of 16 per step gave the LSTM 16x fewer updates per epoch than the DNN,
    # and it underfitted within its budget.
    per_step = max(1, cfg.batch // spec.window) if spec.arch == "lstm" else cfg.batch
    steps_per_epoch = cfg.epoch_steps or max(1, units // min(per_step, units))

    decay = cfg.epochs * steps_per_epoch if cfg.lr_schedule == "cosine" else 0
    opt = Adam(cfg.lr, cfg.b1, cfg.b2, cfg.eps, decay)
    ckpt = Path(out) / CHECKPOINT_FILE if out is not None else None
    resume = ckpt is not None and ckpt.is_file() and not fresh
    fingerprint = run_fingerprint(cfg, spec, shape, xt[:, :2], meta)
    state = _start(spec, cfg, opt, init, fingerprint, ckpt if resume else None)
    if require_checkpoint and not resume:
        raise ConfigError(f"--resume: no checkpoint in {str(out)!r}")
    epoch_fn = make_epoch(
        spec, opt, per_step, k_steps if spec.arch == "lstm" else 0, cfg.epoch_steps
    )
    W = None if weights is None else jnp.asarray(weights)
    data = (jnp.asarray(Xt), jnp.asarray(Yt), W)
    stopped = _epochs(state, epoch_fn, evaluate, data, cfg, spec.arch, ckpt, progress)

    hazard = hazard_fraction if weights is not None else None
    metrics = _metrics(state, evaluate, stopped, y_norm, steps_per_epoch, shape, xt, xv, hazard)
    if spec.arch == "lstm":
        # Stateful execution over whole runs, as the controller runs it (on at most
        # val_max samples' worth of sequences, so its cost is bounded too).
        seqs = val_subset(Xv.shape[0], -(-cfg.val_max // k_steps) if cfg.val_max else 0, cfg.seed)
        ys = stateful(spec)(state["best"], jnp.asarray(Xv[seqs]))
        err = (np.asarray(ys) - Yv[seqs]) ** 2
        metrics["val_mse_stateful"] = float(np.mean(err.mean(axis=(0, 1)) * y_norm.std**2))
    model = TrainedModel(
        spec,
        models.to_tensors(state["best"]),
        x_norm,
        y_norm,
        _model_meta(info, meta, cfg, spec, shape, d, train_idx, val_idx, metrics, state),
    )
    if out is not None:
        save_model(out, model)
    return model


def _check_shapes(features: Any, labels: Any) -> tuple[int, int, int, int]:
    """``(R, K, n, F)`` of ``features``; ConfigError unless ``labels`` is ``(R, K, n, d)``."""
    shape, lshape = tuple(np.shape(features)), tuple(np.shape(labels))
    if len(shape) != 4 or lshape[:3] != shape[:3] or len(lshape) != 4:
        raise ConfigError(
            f"features {shape} and labels {lshape} must be (R, K, n, F) / (R, K, n, d)"
        )
    return shape  # type: ignore[return-value]


def _hazards(cfg: TrainConfig, meta: dict[str, Any]) -> int:
    """The world tokens of the data's scenario in a set model's layout (0 otherwise)."""
    if cfg.arch != "set":
        return 0
    scen = ((meta.get("config") or {}).get("scenario")) or {}
    return hazard_tokens(get_scenario(data_info(meta)["scenario"], str(scen.get("module", ""))))


def _check_encoding(spec: ModelSpec, info: dict[str, Any], cfg: TrainConfig) -> None:
    """ConfigError unless the data's encoding is the one ``spec``'s arch reads."""
    if (spec.arch == "set") != (info["encoding"] == "tokens") or (
        spec.arch == "set" and (info["neighbors"], info["radius"]) != (cfg.tokens, cfg.radius)
    ):
        raise ConfigError(
            f"a {spec.arch} model cannot train on {info['encoding']} features with "
            f"{info['neighbors']} neighbours (set: tokens encoding of --tokens, --radius)"
        )


def _split(
    runs: int, cfg: TrainConfig, split: tuple[np.ndarray, np.ndarray] | None
) -> tuple[np.ndarray, np.ndarray]:
    """The ``(train, val)`` run indices: the seeded split, or ``split`` checked."""
    if split is None:
        return split_runs(runs, cfg.val_fraction, cfg.seed)
    train_idx, val_idx = (np.sort(np.asarray(s, int)) for s in split)
    if np.intersect1d(train_idx, val_idx).size or not (train_idx.size and val_idx.size):
        raise ConfigError("train and validation runs must be disjoint and non-empty")
    return train_idx, val_idx


def _normalizers(
    xt: np.ndarray, yt: np.ndarray, spec: ModelSpec, cfg: TrainConfig, init: TrainedModel | None
) -> tuple[Normalizer, Normalizer]:
    """Input and output normalisers: ``init``'s, else fitted on the training runs."""
    if init is not None:
        return init.x_norm, init.y_norm
    if spec.arch == "set":
        # One mean and std per token value, shared by every slot: the set stays a set.
        d = yt.shape[-1]
        geo, hz = spec.phi_inputs == "geo", spec.hazard_tokens
        return fit_token_normalizer(xt, spec.tokens, d, cfg.std_floor, geo, hz), Normalizer.fit(
            yt, cfg.std_floor
        )
    return Normalizer.fit(xt, cfg.std_floor), Normalizer.fit(yt, cfg.std_floor)


def _normalized(
    x: np.ndarray, y: np.ndarray, x_norm: Normalizer, y_norm: Normalizer, spec: ModelSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Runs ``x (r, K, n, F)``, ``y (r, K, n, d)`` normalised and laid out for ``spec``:
    samples ``(r K n, .)``, or for the LSTM one sequence per (run, agent) ``(r n, K, .)``."""
    k_steps, f, d = x.shape[1], x.shape[-1], y.shape[-1]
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


def _validation(
    spec: ModelSpec, cfg: TrainConfig, Xt: np.ndarray, Xv: np.ndarray, Yv: np.ndarray
) -> tuple[Evaluator, int]:
    """The validation loss of the (at most ``val_max``) validation samples, and the
    number of training units an epoch draws from (samples; LSTM: windows)."""
    if spec.arch == "lstm":
        k_steps, f, d = Xv.shape[1], Xv.shape[-1], Yv.shape[-1]
        j, _ = windows(k_steps, spec.window)
        w = spec.window
        Xw = np.stack([Xv[:, i * w : (i + 1) * w] for i in range(j)], 1).reshape(-1, w, f)
        Yw = np.stack([Yv[:, i * w : (i + 1) * w] for i in range(j)], 1).reshape(-1, w, d)
        keep = val_subset(Xw.shape[0], cfg.val_max // w if cfg.val_max else 0, cfg.seed)
        return Evaluator(spec, Xw[keep], Yw[keep], max(1, cfg.eval_chunk // w)), Xt.shape[0] * j
    keep = val_subset(Xv.shape[0], cfg.val_max, cfg.seed)
    return Evaluator(spec, Xv[keep], Yv[keep], cfg.eval_chunk), Xt.shape[0]


def _start(
    spec: ModelSpec,
    cfg: TrainConfig,
    opt: Adam,
    init: TrainedModel | None,
    fingerprint: str,
    resume: Path | None,
) -> dict[str, Any]:
    """The training state to start from: the checkpoint ``resume``'s (ConfigError if
    made with another config or data), else the initial weights (``init``'s or seeded)."""
    params = (
        models.from_tensors(spec, init.tensors)
        if init is not None
        else models.init_params(spec, cfg.seed)
    )
    opt_state = opt.transform().init(params)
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
    if resume is not None:
        loaded = load_checkpoint(resume, spec, opt_state)
        if loaded["fingerprint"] != fingerprint:
            raise ConfigError(
                f"{str(resume)!r} was made with another training config or dataset; "
                "use another --out or --fresh to discard it"
            )
        state.update(loaded)
    return state


def _epochs(
    state: dict[str, Any],
    epoch_fn: Callable,
    evaluate: Evaluator,
    data: tuple[jax.Array, jax.Array, jax.Array | None],
    cfg: TrainConfig,
    arch: str,
    ckpt: Path | None,
    progress: bool,
) -> str:
    """Run epochs on ``state`` (updated in place, checkpointed after each) until a
    stopping rule holds; returns which: ``epochs``, ``patience``, ``budget`` or
    ``diverged``."""
    X, Y, W = data
    key = jax.random.key(cfg.seed)
    budget = cfg.budget_seconds()
    stopped = "epochs"
    bar = progress_bar(
        total=cfg.epochs,
        initial=state["epoch"],
        desc=f"train {arch}",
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
                save_checkpoint(ckpt, state)
            bar.update(1)
            bar.set_postfix(
                train=f"{train_loss:.4g}", val=f"{val:.4g}", best=f"{state['best_val']:.4g}"
            )
    return stopped


def _metrics(
    state: dict[str, Any],
    evaluate: Evaluator,
    stopped: str,
    y_norm: Normalizer,
    steps_per_epoch: int,
    shape: tuple[int, int, int, int],
    xt: np.ndarray,
    xv: np.ndarray,
    hazard_fraction: float | None,
) -> dict[str, Any]:
    """The fit's ``metrics`` of ``model.json``: how it stopped, its losses and costs
    (``hazard_fraction``: of the training samples weighted up, while hazard or pair
    weighting is on)."""
    _, k_steps, agents, _ = shape
    per_comp = evaluate(state["best"])
    history = state["history"]
    return {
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
        **({"hazard_fraction": hazard_fraction} if hazard_fraction is not None else {}),
        "device": str(jax.devices()[0].platform),
        "jax": jax.__version__,
    }


def _model_meta(
    info: dict[str, Any],
    meta: dict[str, Any],
    cfg: TrainConfig,
    spec: ModelSpec,
    shape: tuple[int, int, int, int],
    d: int,
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    metrics: dict[str, Any],
    state: dict[str, Any],
) -> dict[str, Any]:
    """The trained model's ``model.json`` fields beside its spec and normalisers."""
    runs, k_steps, agents, f = shape
    return {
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
            "seeds": jsonable(meta.get("seeds", [])),
            "runs": runs,
            "control_steps": k_steps,
            "agents": agents,
            "train_runs": train_idx.tolist(),
            "val_runs": val_idx.tolist(),
            **({"dagger_rounds": meta["dagger_rounds"]} if "dagger_rounds" in meta else {}),
            # The data's identity: their fingerprint and the run config that made them.
            **({"fingerprint": meta["fingerprint"]} if meta.get("fingerprint") else {}),
            **({"generate": jsonable(meta["config"])} if meta.get("config") else {}),
        },
        **({"recipe": meta["recipe"]} if meta.get("recipe") else {}),
        "training": {**dataclasses.asdict(cfg), "parameters": param_count(spec)},
        "provenance": provenance(meta, cfg, float(metrics["wall_seconds"])),
        "metrics": metrics,
        "history": state["history"],
    }
