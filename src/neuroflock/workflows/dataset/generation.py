"""Generating a store: CMPC closed loops computed chunk by chunk, here, in pool
processes (:func:`neuroflock.workflows.pool.run_jobs`) or as Ray tasks.

A chunk's computation depends only on the store's metadata and its index
(:func:`_chunk_job`), so every worker writes exactly what the coordinator would.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.api import check_config
from neuroflock.controllers import make_controller
from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.locks import folder_lock
from neuroflock.core.progress import progress_bar
from neuroflock.learning.features import (
    DEFAULT_NEIGHBORS,
    ENCODINGS,
    ControlSteps,
    encode_trajectory,
)
from neuroflock.plants import make_plant
from neuroflock.scenarios import Scenario, initial_state, scenario_of
from neuroflock.simulation import LoopOptions, make_dynamics, run_closed_loop
from neuroflock.workflows.dataset.integrity import ChunkFiles, chunks_done, warn_no_records
from neuroflock.workflows.dataset.layout import (
    config_of,
    differences,
    layout_from_meta,
    layout_of,
    store_metadata,
)
from neuroflock.workflows.dataset.store import (
    create_store,
    open_group,
    remove_partial_files,
    write_chunk,
)
from neuroflock.workflows.pool import import_ray, init_ray, run_jobs

# ----------------------------------------------------------------------------- computing


@lru_cache(maxsize=4)
def _machinery(cfg: RunConfig) -> tuple[Any, Any, Any, Scenario]:
    """Controller, params, dynamics and scenario of ``cfg`` (cached: equal configs hit
    the jit caches of the closed-loop runner)."""

    scen = scenario_of(cfg)
    controller, params = make_controller(cfg, scen)
    plant = make_plant(cfg.plant, scen.dim)
    return controller, params, make_dynamics(plant, scen, cfg.scenario.predator_factor), scen


def compute_chunk(
    cfg: RunConfig,
    chunk: int,
    chunk_runs: int,
    encoding: str = "relative",
    neighbors: int = DEFAULT_NEIGHBORS,
    progress: Callable[[float], None] | None = None,
) -> dict[str, np.ndarray]:
    """Simulate chunk ``chunk`` (runs ``chunk * chunk_runs ..``) under CMPC and encode it.

    Args:
      cfg: the dataset's config (controller ``cmpc``).
      chunk, chunk_runs: which chunk, and the runs per chunk (the batch shape).
      encoding, neighbors: the feature encoder's settings.
      progress: called with the (fractional) number of runs just completed.
    Returns:
      The chunk's rows of every array in :data:`ARRAYS` (NumPy float32, shapes of
      :meth:`Layout.shapes` with R = the runs of this chunk).
    """
    import jax
    import jax.numpy as jnp

    controller, params, dyn, scen = _machinery(cfg)
    start = chunk * chunk_runs
    count = min(chunk_runs, cfg.runs - start)
    if count < 1:
        raise ValueError(f"chunk {chunk} is past the last run")
    state = initial_state(cfg, runs=count, first_run=cfg.first_run + start)
    if count < chunk_runs:
        # Pad with copies of the last flock: every chunk has the same batch shape
        # (one compiled program); the copies' results are dropped below.
        state = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], chunk_runs - count, axis=0)]), state
        )
    k = cfg.control_steps
    step_progress = None if progress is None else (lambda steps: progress(count * steps / k))
    traj = run_closed_loop(
        controller, params, state, dyn, k, options=LoopOptions(progress=step_progress)
    )
    if traj.nonfinite is not None:
        # A diverging CMPC run would store NaN labels (or a short chunk): refuse it.
        runs = [cfg.first_run + start + b for b in traj.nonfinite["flocks"] if b < count]
        raise ConfigError(
            f"CMPC's state went non-finite (NaN or inf) at control step "
            f"{traj.nonfinite['step']} of run(s) {runs} of seed {cfg.seed}: check the "
            "cmpc.* and scenario.* values of this config"
        )
    pos, vel = traj.control_pos(), traj.control_vel()
    pred_pos, pred_vel = traj.control_pred_pos(), traj.pred_vel[:, :: traj.eta]
    steps = ControlSteps(
        pos[:, :k], vel[:, :k], pred_pos[:, :k], pred_vel[:, :k], traj.obstacles, traj.target
    )
    feats = encode_trajectory(
        steps,
        scenario=scen,
        encoding=encoding,
        neighbors=neighbors,
    )
    out = {
        "features": feats,
        "labels": traj.acc,
        "pos": pos,
        "vel": vel,
        "pred_pos": pred_pos,
        "pred_vel": pred_vel,
        "obstacles": traj.obstacles,
        "target": traj.target,
    }
    return {name: np.asarray(a[:count], dtype=np.float32) for name, a in out.items()}


def _chunk_job(path: str, chunk: int, cache_dir: str | None = None) -> int:
    """Compute chunk ``chunk`` of the store at ``path`` and write it (worker entry point).

    Everything comes from the store's metadata, so a worker (local process or Ray
    task) computes exactly what the coordinator would. Returns ``chunk``.
    """
    if cache_dir:
        import jax

        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    group, meta = open_group(Path(path), mode="r+")
    layout = layout_from_meta(meta)
    arrays = compute_chunk(
        config_of(meta), chunk, layout.chunk_runs, meta["encoding"], meta["neighbors"]
    )
    write_chunk(group, layout, chunk, arrays)
    return chunk


def _compilation_cache_dir() -> str | None:
    """The persistent compilation cache of this process, for workers to share."""
    import jax

    return jax.config.jax_compilation_cache_dir or None


# ----------------------------------------------------------------------------- generate


def _prepare(
    cfg: RunConfig, out: Path, chunk_runs: int, encoding: str, neighbors: int
) -> tuple[Any, dict[str, Any]]:
    """Open the store at ``out`` for ``cfg`` (creating it), or refuse a foreign one."""
    scen = scenario_of(cfg)
    layout = layout_of(cfg, scen, chunk_runs, neighbors)
    wanted = store_metadata(cfg, scen, layout, encoding, neighbors)
    if out.exists() and not out.is_dir():
        raise FileFormatError(f"{str(out)!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        group, meta = open_group(out, mode="r+")
        diffs = differences(meta, wanted)
        if diffs:
            raise FileFormatError(
                f"{out} was made with a different config ({'; '.join(diffs)}): "
                "use another output folder or the same settings"
            )
        code = [(k, meta.get(k), wanted[k]) for k in ("version", "git_commit")]
        changed = [f"{k} {a} -> {b}" for k, a, b in code if a != b and a and b]
        if changed and not all(chunks_done(group)):
            # Same config, other code: allowed (the metadata keeps the first), but said.
            print(
                f"neuroflock: note: finishing {out} with other code ({', '.join(changed)})",
                file=sys.stderr,
            )
        return group, meta
    create_store(out, wanted)
    return open_group(out, mode="r+")


def check_request(
    cfg: RunConfig, chunk_runs: int, workers: int, encoding: str, neighbors: int
) -> None:
    """ConfigError (one line) unless :func:`generate` can make the store asked for: the
    config, encoding, chunk and worker counts, and enough agents for ``neighbors``."""

    check_config(cfg)
    if encoding not in ENCODINGS:
        raise ConfigError(f"unknown encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    if encoding == "tokens":
        # The store keeps the trajectories; `train --arch set` builds tokens from them.
        raise ConfigError("generate stores slot features; train --arch set makes the tokens")
    if chunk_runs < 1:
        raise ConfigError(f"--chunk-runs must be at least 1, got {chunk_runs}")
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    if neighbors < 1:
        raise ConfigError(f"the features need at least 1 neighbour, got {neighbors}")
    if cfg.scenario.agents < neighbors + 1:
        raise ConfigError(
            f"the features need {neighbors} neighbours: scenario.agents must be at least "
            f"{neighbors + 1}, got {cfg.scenario.agents}"
        )


@contextlib.contextmanager
def _progress_bar(enabled: bool, total: int, done: int, desc: str) -> Iterator[Any]:

    with progress_bar(
        total=total,
        initial=done,
        desc=desc,
        unit="run",
        disable=not enabled,
        file=sys.stderr,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total} runs "
        "[{elapsed}<{remaining}, {rate_fmt}]",
        smoothing=0.1,
    ) as bar:
        yield bar


def generate(
    cfg: RunConfig,
    out: str | Path,
    *,
    chunk_runs: int = 10,
    workers: int = 1,
    ray_address: str | None = None,
    encoding: str = "relative",
    progress: bool = True,
    neighbors: int = DEFAULT_NEIGHBORS,
) -> Path:
    """Generate (or finish) the CMPC training set of ``cfg`` in the zarr store ``out``.

    Args:
      cfg: the runs: scenario, ``runs`` flocks of ``agents``, ``time``, ``seed`` and
        ``first_run``; the controller is CMPC whatever ``cfg.controller`` says.
      out: the store's folder; created, or resumed if it holds a store of the same
        config: chunks marked done whose files match their integrity records are
        kept, damaged ones (and unfinished ones) are computed again. While it runs,
        ``out`` is locked (:func:`neuroflock.core.locks.folder_lock`).
      chunk_runs: runs per chunk: one zarr chunk and one jitted batch of flocks.
      workers: local processes (spawned) computing chunks in parallel; with
        ``ray_address``, the CPUs of a local Ray cluster.
      ray_address: spread chunks over a Ray cluster: ``"local"`` starts one on this
        machine, anything else is passed to ``ray.init(address=...)`` (``out`` must
        then be on a file system every node sees). Needs ``neuroflock[cluster]``.
      encoding: feature encoding, ``relative`` or ``absolute``.
      progress: show a progress bar (runs done, ETA) on stderr.
      neighbors: the encoder's neighbourhood size N.
    Returns:
      The store's path.
    Raises:
      ConfigError: bad settings, or another process writes to ``out`` (the message
      names its pid, host and start time). FileFormatError: ``out`` holds something
      else, or a store made with another config.
    """
    cfg = dataclasses.replace(cfg, controller="cmpc")
    check_request(cfg, chunk_runs, workers, encoding, neighbors)
    if ray_address is not None:
        import_ray()  # fail before any work when Ray is missing
    out = Path(out).absolute()
    # One writer per folder: a second generate on it would redo (or, creating it,
    # delete) the first one's work. Workers write under their coordinator's lock.
    with folder_lock(out, what="generate"):
        _generate_locked(cfg, out, chunk_runs, workers, ray_address, encoding, progress, neighbors)
    return out


def _generate_locked(
    cfg: RunConfig,
    out: Path,
    chunk_runs: int,
    workers: int,
    ray_address: str | None,
    encoding: str,
    progress: bool,
    neighbors: int,
) -> None:
    """:func:`generate`'s work, under the output folder's lock."""
    # Under the lock no other run creates this store, so any creation folder of it is
    # a killed run's (removing live ones here was the race of two generates).
    for stale in out.parent.glob(f".{out.name}.creating-*"):
        shutil.rmtree(stale, ignore_errors=True)
    group, meta = _prepare(cfg, out, chunk_runs, encoding, neighbors)
    layout = layout_from_meta(meta)
    files = ChunkFiles.of(group)
    remove_partial_files(out)
    done = chunks_done(group)
    damaged = files.damage([int(c) for c in np.flatnonzero(done)], full=True)
    if damaged:
        bad = sorted({d.chunk for d in damaged})
        listed = "; ".join(d.describe() for d in damaged[:3])
        more = f"; and {len(damaged) - 3} more" if len(damaged) > 3 else ""
        print(
            f"neuroflock: note: {out}: regenerating {len(bad)} damaged chunk"
            f"{'s' if len(bad) != 1 else ''} ({listed}{more})",
            file=sys.stderr,
        )
        done[bad] = False
    if not files.checksums:
        warn_no_records(out)
    pending = [c for c in range(layout.chunks) if not done[c]]
    # Damaged chunks and any leftovers of unfinished ones go before they are redone.
    files.reset(pending)
    runs_of = {c: len(range(layout.runs)[layout.chunk_slice(c)]) for c in range(layout.chunks)}
    done_runs = sum(runs_of[c] for c in range(layout.chunks) if done[c])
    desc = f"generate {cfg.scenario.name}"
    with _progress_bar(progress, layout.runs, done_runs, desc) as bar:
        if not pending:
            pass
        elif ray_address is not None:
            _run_ray(out, pending, runs_of, ray_address, workers, bar)
        elif workers > 1:
            _run_processes(out, pending, runs_of, workers, bar)
        else:
            for c in pending:
                before = bar.n
                arrays = compute_chunk(
                    cfg, c, layout.chunk_runs, encoding, neighbors, progress=bar.update
                )
                write_chunk(group, layout, c, arrays)
                bar.n = before + runs_of[c]  # exact count after fractional updates
                bar.refresh()


def _run_processes(
    out: Path, pending: list[int], runs_of: dict[int, int], workers: int, bar: Any
) -> None:
    """Chunks over ``workers`` pool processes; each writes its own chunks.

    :func:`run_jobs` is the package's one local pool: spawned workers with one XLA
    thread each, so that W workers use W cores, stopped with their coordinator.
    """
    cache = _compilation_cache_dir()
    jobs = [(f"chunk {c}", partial(_chunk_job, str(out), c, cache)) for c in pending]
    run_jobs(jobs, workers, on_done=lambda _name, c: bar.update(runs_of[c]))


def _run_ray(
    out: Path, pending: list[int], runs_of: dict[int, int], address: str, workers: int, bar: Any
) -> None:
    """Chunks as Ray tasks (one CPU each); every task writes its own chunk into the store."""
    ray = import_ray()
    started = False
    if not ray.is_initialized():
        init_ray(ray, address, workers if workers > 1 else os.cpu_count() or 1)
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=2)(_chunk_job)
        cache = _compilation_cache_dir()
        refs = {task.remote(str(out), c, cache): c for c in pending}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                c = refs.pop(ref)
                ray.get(ref)
                bar.update(runs_of[c])
    finally:
        if started:
            ray.shutdown()
