"""Training data from CMPC closed loops: a resumable, chunked zarr store (SPEC section 4).

:func:`generate` runs CMPC on ``cfg.runs`` seeded flocks and stores, for every run,
control step k = 0..K-1 and agent, the agent's feature vector (the shared encoder
:func:`neuroflock.learning.features.encode` on the state at the start of control
step k) and CMPC's label, the bounded acceleration it applied at step k
(``Trajectory.acc[:, k]``), with the raw trajectories at control steps so that
features can be recomputed with another encoding (:meth:`Dataset.encode`).
:func:`open_dataset` reads a store back.

Store layout (zarr v3, one directory; R runs, K control steps, n agents, d dims,
P predators (0 or 1), M obstacles, F features; float32 unless said)::

    DATA/zarr.json      group attributes: the metadata (see ``Dataset.meta``)
    DATA/features       (R, K, n, F)   encoder output at the start of step k
    DATA/labels         (R, K, n, d)   CMPC's bounded acceleration at step k
    DATA/pos, vel       (R, K+1, n, d) agents at control steps 0..K (K: final state)
    DATA/pred_pos       (R, K+1, P, d) predator at control steps
    DATA/pred_vel       (R, K+1, P, d)
    DATA/obstacles      (R, M, 6)      rows [kind, cx, cy, p1, p2, theta]
    DATA/target         (R, d)         zeros when the scenario has no target
    DATA/done           (C,) uint8     1 once chunk c is completely written
    DATA/integrity      (C, A, 40) uint8  chunk c's record: per array a of ARRAYS, the
                        size (uint64, little-endian) and blake2b-256 digest of its
                        stored chunk file (size 2**64-1: no file was stored)

Every array is chunked by run: one zarr chunk holds ``chunk_runs`` runs (the last
may hold fewer), and a chunk of runs is also the unit of work: its flocks are
simulated as one batch of the fixed shape ``chunk_runs`` inside one jitted program
(a short last chunk is padded with copies of its last flock, which are dropped), by
the calling process, by ``workers`` local processes, or by Ray tasks, each writing
its own chunks. Float arrays are filled with NaN until written.

Resumable: all arrays are created up front with their final shapes (in a temporary
directory renamed into place, so a half-created store never exists under the real
name); a chunk's arrays are written first and its ``done`` element last, every
file written atomically by zarr. A chunk counts as done only once its marker is
set, so a run killed at any moment and started again recomputes exactly the
unfinished chunks, and, because a chunk's computation depends only on the config
and its index, ends with the same bytes an uninterrupted run writes. A store made
with another config (or encoding or chunk size) refuses to be extended.

Integrity: a chunk is committed by writing its arrays, then its integrity record
(the size and checksum of every chunk file it stored, read back from disk), then its
``done`` element. Every read through :class:`Dataset` checks the files of the done
chunks it touches against their record before zarr decodes them (once per chunk and
array per opened Dataset), so a deleted, truncated, emptied or altered chunk file is
a :class:`FileFormatError` naming the store, array and runs, never NaN, garbage or a
crash in the decompressor. ``generate`` checks every done chunk when it starts and
regenerates exactly the damaged ones, which (being deterministic) then hold the same
bytes as before. Stores written before the records existed (no ``integrity`` in the
metadata) are read with a warning: only missing or truncated files (sizes against
the blosc header) can be found there, not altered bytes.

One writer at a time: ``generate`` holds :func:`neuroflock.core.locks.folder_lock`
on its output folder (a second one gets a ConfigError naming the holder). Temporary
files are zarr's ``*.partial`` files inside the store and ``.NAME.creating-*``
folders beside it; a killed run's leftovers are removed when the next run starts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import os
import shutil
import sys
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.api import check_config
from neuroflock.controllers import make_controller
from neuroflock.core.config import RunConfig, from_dict, run_identity
from neuroflock.core.errors import ConfigError, FileFormatError, NeuroflockError
from neuroflock.core.locks import folder_lock
from neuroflock.core.progress import progress_bar
from neuroflock.core.version import __version__, git_commit
from neuroflock.learning.features import (
    DEFAULT_NEIGHBORS,
    ENCODINGS,
    encode_trajectory,
    feature_names,
    feature_size,
)
from neuroflock.plants import make_plant
from neuroflock.scenarios import (
    Scenario,
    initial_state,
    scenario_names,
    scenario_of,
)
from neuroflock.simulation import make_dynamics, run_closed_loop
from neuroflock.workflows.pool import worker_init

FORMAT = "neuroflock-dataset-v1"
ARRAYS: tuple[str, ...] = (
    "features",
    "labels",
    "pos",
    "vel",
    "pred_pos",
    "pred_vel",
    "obstacles",
    "target",
)
MARKER = "done"
INTEGRITY = "integrity"
HASH = "blake2b-256"
_DIGEST = 32
_ENTRY = 8 + _DIGEST  # uint64 little-endian file size, then the file's digest
_ABSENT = 2**64 - 1  # the size recorded for a chunk that zarr stored no file for
_BLOSC_HEADER = 16  # c-blosc frame header; bytes 12..16 hold the frame's total size
REPAIR = "run the same generate command again to regenerate the damaged chunks"
LABEL = "bounded CMPC acceleration applied at control step k (Trajectory.acc[:, k])"
_DIMS = {
    "features": ("run", "step", "agent", "feature"),
    "labels": ("run", "step", "agent", "component"),
    "pos": ("run", "step", "agent", "component"),
    "vel": ("run", "step", "agent", "component"),
    "pred_pos": ("run", "step", "predator", "component"),
    "pred_vel": ("run", "step", "predator", "component"),
    "obstacles": ("run", "obstacle", "field"),
    "target": ("run", "component"),
}


# ----------------------------------------------------------------------------- layout


@dataclasses.dataclass(frozen=True)
class Layout:
    """Shapes of a store: R runs, K control steps, n agents, d dims, P, M, F, chunking."""

    runs: int
    control_steps: int
    agents: int
    dim: int
    predators: int
    obstacles: int
    features: int
    chunk_runs: int

    @property
    def chunks(self) -> int:
        """Number of chunks of runs C = ceil(R / chunk_runs)."""
        return -(-self.runs // self.chunk_runs)

    @property
    def samples(self) -> int:
        """Number of (state, action) samples R * K * n."""
        return self.runs * self.control_steps * self.agents

    def chunk_slice(self, chunk: int) -> slice:
        """The runs (store rows) of ``chunk``."""
        start = chunk * self.chunk_runs
        return slice(start, min(start + self.chunk_runs, self.runs))

    def shapes(self) -> dict[str, tuple[int, ...]]:
        r, k, n, d, p, m = (
            self.runs,
            self.control_steps,
            self.agents,
            self.dim,
            self.predators,
            self.obstacles,
        )
        return {
            "features": (r, k, n, self.features),
            "labels": (r, k, n, d),
            "pos": (r, k + 1, n, d),
            "vel": (r, k + 1, n, d),
            "pred_pos": (r, k + 1, p, d),
            "pred_vel": (r, k + 1, p, d),
            "obstacles": (r, m, 6),
            "target": (r, d),
        }


def _layout(cfg: RunConfig, scenario: Scenario, chunk_runs: int, neighbors: int) -> Layout:
    return Layout(
        runs=cfg.runs,
        control_steps=cfg.control_steps,
        agents=cfg.scenario.agents,
        dim=scenario.dim,
        predators=1 if scenario.has_predator else 0,
        obstacles=cfg.scenario.obstacles if scenario.has_obstacles else 0,
        features=feature_size(scenario, neighbors),
        chunk_runs=min(chunk_runs, cfg.runs),
    )


def _layout_from_meta(meta: dict[str, Any]) -> Layout:
    return Layout(**meta["layout"])


# ----------------------------------------------------------------------------- metadata


def _plain(data: Any) -> Any:
    """``data`` as JSON would give it back (tuples become lists)."""
    return json.loads(json.dumps(data))


def _metadata(
    cfg: RunConfig, scenario: Scenario, layout: Layout, encoding: str, neighbors: int
) -> dict[str, Any]:
    first = cfg.first_run
    return _plain(
        {
            "format": FORMAT,
            "version": __version__,
            "git_commit": git_commit(),
            "config": run_identity(cfg),
            "scenario": scenario.name,
            "dim": scenario.dim,
            "controller": cfg.controller,
            "encoding": encoding,
            "neighbors": neighbors,
            "feature_size": layout.features,
            "feature_names": feature_names(scenario, neighbors),
            "label": LABEL,
            "predator_model": cfg.cmpc.predator_model,
            "seeds": {
                "seed": cfg.seed,
                "runs": list(range(first, first + cfg.runs)),
                "rule": "agents: numpy default_rng([seed, run]); "
                "obstacles and predator: default_rng([seed, run, 1])",
            },
            "counts": {
                "runs": layout.runs,
                "control_steps": layout.control_steps,
                "agents": layout.agents,
                "samples": layout.samples,
                "chunks": layout.chunks,
                "chunk_runs": layout.chunk_runs,
            },
            "layout": dataclasses.asdict(layout),
            "time": {"dt": cfg.plant.dt, "eta": cfg.plant.eta, "control_dt": cfg.plant.control_dt},
            "amax": cfg.plant.amax,
            # Stores without this key predate integrity records (read with a warning).
            "integrity": HASH,
        }
    )


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def _differences(stored: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """``key: stored -> wanted`` for every differing field of the two metadata dicts."""
    keys = ("config", "encoding", "neighbors", "layout")
    a = _flatten({k: stored.get(k) for k in keys})
    b = _flatten({k: wanted.get(k) for k in keys})
    diffs = []
    for key in sorted(set(a) | set(b)):
        if a.get(key, "<missing>") != b.get(key, "<missing>"):
            name = key.removeprefix("config.")
            diffs.append(f"{name}: {a.get(key, '<missing>')!r} -> {b.get(key, '<missing>')!r}")
    return diffs


# ----------------------------------------------------------------------------- store I/O


def _open_group(path: Path, mode: str = "r") -> Any:
    """The store's zarr group and metadata; FileFormatError if it is not a dataset."""
    import zarr

    if not path.exists():
        raise FileFormatError(f"dataset {str(path)!r} not found")
    try:
        group = zarr.open_group(str(path), mode=mode, zarr_format=3)
        meta = dict(group.attrs)
    except Exception:  # zarr raises many types for a foreign or damaged folder
        raise FileFormatError(
            f"{str(path)!r} is not a readable neuroflock dataset (corrupt or foreign)"
        ) from None
    if meta.get("format") != FORMAT:
        raise FileFormatError(
            f"{str(path)!r} is not a neuroflock dataset (format {meta.get('format')!r}, "
            f"expected {FORMAT!r})"
        )
    try:
        layout = _layout_from_meta(meta)
        shapes = {
            **layout.shapes(),
            MARKER: (layout.chunks,),
            INTEGRITY: (layout.chunks, len(ARRAYS), _ENTRY),
        }
        names = (*ARRAYS, MARKER, *((INTEGRITY,) if meta.get("integrity") else ()))
        for name in names:
            if tuple(group[name].shape) != shapes[name]:
                raise ValueError(name)
    except Exception:
        raise FileFormatError(
            f"{str(path)!r} is a damaged neuroflock dataset (missing or misshapen arrays)"
        ) from None
    return group, meta


def _create_store(path: Path, meta: dict[str, Any]) -> None:
    """Create every array of the store with its final shape, then rename it to ``path``.

    Only under the output folder's lock (another run's temporary folder is not
    created beside it meanwhile).
    """
    import zarr
    from zarr.codecs import BloscCodec, BloscShuffle

    layout = _layout_from_meta(meta)
    tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex}"
    # Byte shuffling groups the float32s' exponent bytes: several times smaller than
    # plain zstd on trajectories. Deterministic, so equal data gives equal files.
    compressors = [BloscCodec(cname="zstd", clevel=5, shuffle=BloscShuffle.shuffle)]
    try:
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        for name, shape in layout.shapes().items():
            chunks = (layout.chunk_runs, *(max(s, 1) for s in shape[1:]))
            group.create_array(
                name,
                shape=shape,
                chunks=chunks,
                dtype="float32",
                fill_value=np.nan,
                compressors=compressors,
                dimension_names=_DIMS[name],
            )
        group.create_array(
            MARKER,
            shape=(layout.chunks,),
            chunks=(1,),
            dtype="uint8",
            fill_value=0,
            compressors=None,
            dimension_names=("chunk",),
        )
        # One chunk (one file) per chunk of runs: workers write their own rows only.
        group.create_array(
            INTEGRITY,
            shape=(layout.chunks, len(ARRAYS), _ENTRY),
            chunks=(1, len(ARRAYS), _ENTRY),
            dtype="uint8",
            fill_value=0,
            compressors=None,
            dimension_names=("chunk", "array", "byte"),
            attributes={
                "hash": HASH,
                "arrays": list(ARRAYS),
                "entry": "uint64 little-endian size of the array's chunk file, then its "
                f"{HASH} digest; size {_ABSENT} if zarr stored no file",
            },
        )
        group.attrs.update(meta)
        if path.is_dir():
            path.rmdir()  # an empty folder (checked by the caller) is replaced
        os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _remove_partial_files(path: Path) -> None:
    """Delete zarr's temporary ``*.partial`` files left by a killed writer.

    Every file of the store (arrays, markers, integrity records) is written by zarr
    under such a name and renamed into place, so this covers all of them.
    """
    for root, _dirs, files in os.walk(path):
        for f in files:
            if f.endswith(".partial"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(root, f))


@dataclasses.dataclass(frozen=True)
class Damage:
    """One damaged chunk file: the array, the chunk, its runs (store rows, inclusive)."""

    array: str
    chunk: int
    runs: tuple[int, int]
    reason: str

    def describe(self) -> str:
        a, b = self.runs
        return f"{self.array} chunk {self.chunk} (runs {a}..{b}): {self.reason}"


def _digest(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=_DIGEST).digest()


def _blosc_problem(size: int, head: bytes) -> str | None:
    """Why a blosc frame of ``size`` bytes starting with ``head`` cannot be whole.

    A c-blosc frame's header records its total size; the decompressor trusts it, so a
    truncated file must be refused before it is decoded.
    """
    if size < _BLOSC_HEADER:
        return f"is {'empty' if size == 0 else 'truncated'} ({size} bytes)"
    total = int.from_bytes(head[12:16], "little")
    if head[0] not in (1, 2) or total != size:
        return f"is truncated or corrupted ({size} bytes, its header says {total})"
    return None


class _Files:
    """Where a store keeps each chunk's files, and their checks against the records."""

    def __init__(self, root: Path, group: Any, meta: dict[str, Any]) -> None:
        self.root = root
        self.layout = _layout_from_meta(meta)
        self.checksums = bool(meta.get("integrity"))
        self._meta = {name: group[name].metadata for name in (*ARRAYS, MARKER)}
        if self.checksums:
            self._meta[INTEGRITY] = group[INTEGRITY].metadata
        # An array with a zero-sized axis (no predator, no obstacles) stores no chunks.
        self._stored = {name: all(group[name].cdata_shape[1:]) for name in ARRAYS}

    @classmethod
    def of(cls, group: Any) -> _Files:
        return cls(Path(group.store.root) / group.path, group, dict(group.attrs))

    def runs(self, chunk: int) -> tuple[int, int]:
        rows = range(self.layout.runs)[self.layout.chunk_slice(chunk)]
        return rows[0], rows[-1]

    def key(self, name: str, chunk: int) -> str | None:
        """The store-relative path of ``name``'s file of ``chunk`` (None: it has none)."""
        if name in ARRAYS and not self._stored[name]:
            return None
        ndim = {MARKER: 1, INTEGRITY: 3}.get(name) or len(self.layout.shapes()[name])
        return f"{name}/{self._meta[name].encode_chunk_key((chunk, *([0] * (ndim - 1))))}"

    def path(self, name: str, chunk: int) -> Path | None:
        key = self.key(name, chunk)
        return None if key is None else self.root / key

    def done(self, chunk: int) -> bool:
        """Chunk ``chunk``'s marker, read as raw bytes (uncompressed: one byte, 1)."""
        try:
            return self.path(MARKER, chunk).read_bytes() == b"\x01"  # type: ignore[union-attr]
        except OSError:
            return False  # missing (not done) or unreadable (redone)

    def entry(self, name: str, chunk: int) -> bytes:
        """The record entry of ``name``'s file of ``chunk`` as it is on disk now."""
        path = self.path(name, chunk)
        try:
            data = path.read_bytes() if path is not None else None
        except FileNotFoundError:
            data = None
        if data is None:
            return _ABSENT.to_bytes(8, "little") + bytes(_DIGEST)
        return len(data).to_bytes(8, "little") + _digest(data)

    def record(self, chunk: int) -> dict[str, tuple[int, bytes]] | str:
        """Chunk ``chunk``'s recorded ``{array: (size, digest)}``, or why it is unusable."""
        try:
            raw = self.path(INTEGRITY, chunk).read_bytes()  # type: ignore[union-attr]
        except FileNotFoundError:
            return "its integrity record is missing"
        except OSError as exc:
            return f"its integrity record cannot be read ({exc.strerror})"
        if len(raw) != len(ARRAYS) * _ENTRY:
            return f"its integrity record is damaged ({len(raw)} bytes)"
        out = {}
        for i, name in enumerate(ARRAYS):
            e = raw[i * _ENTRY : (i + 1) * _ENTRY]
            out[name] = (int.from_bytes(e[:8], "little"), e[8:])
        return out

    def check(
        self,
        name: str,
        chunk: int,
        *,
        done: bool,
        full: bool = True,
        record: dict[str, tuple[int, bytes]] | str | None = None,
    ) -> str | None:
        """Why ``name``'s file of ``chunk`` must not be decoded, or None if it may.

        A done chunk of a store with records is checked against them (``full``: size
        and checksum; else the size only). Other chunks (unfinished ones, or a store
        without records) get the checks that need no record: a done chunk's file
        exists, and a present file is a whole blosc frame.
        """
        path = self.path(name, chunk)
        key = self.key(name, chunk)
        if done and self.checksums:
            rec = self.record(chunk) if record is None else record
            if isinstance(rec, str):
                return rec
            size, digest = rec[name]
            try:
                if full:
                    data = path.read_bytes() if path is not None else None
                    now = None if data is None else len(data)
                else:
                    now = path.stat().st_size if path is not None else None
            except FileNotFoundError:
                now = None
            if size == _ABSENT:
                return None if now is None else f"file {key} exists but none was recorded"
            if now is None:
                return f"file {key} is missing"
            if now != size:
                what = "is empty" if now == 0 else f"has {now} bytes"
                return f"file {key} {what}, {size} recorded (truncated or replaced)"
            if full and _digest(data) != digest:
                return f"file {key} does not match its checksum (altered)"
            return None
        if path is None:
            return None
        try:
            with open(path, "rb") as fh:
                size = os.fstat(fh.fileno()).st_size
                head = fh.read(_BLOSC_HEADER)
        except FileNotFoundError:
            # zarr would read the fill value (NaN) for the runs of a done chunk.
            return f"file {key} is missing" if done else None
        problem = _blosc_problem(size, head)
        return None if problem is None else f"file {key} {problem}"

    def damage(self, chunks: list[int], *, full: bool = True) -> list[Damage]:
        """Every damaged file of the done chunks ``chunks``, one Damage per file."""
        found = []
        for c in chunks:
            rec = self.record(c) if self.checksums else None
            if isinstance(rec, str):  # no usable record: the whole chunk is suspect
                found.append(Damage("integrity", c, self.runs(c), rec))
                continue
            for name in ARRAYS:
                why = self.check(name, c, done=True, full=full, record=rec)
                if why is not None:
                    found.append(Damage(name, c, self.runs(c), why))
        return found

    def reset(self, chunks: list[int]) -> None:
        """Make ``chunks`` unfinished and empty: marker first, then record and data.

        Rewriting a short last chunk makes zarr read the old file to merge into it;
        deleting the files first means a damaged one is never decoded.
        """
        for c in chunks:
            for name in (MARKER, INTEGRITY, *ARRAYS):
                path = self.path(name, c) if name != INTEGRITY or self.checksums else None
                if path is not None:
                    with contextlib.suppress(FileNotFoundError):
                        path.unlink()


def damage_message(path: str | Path, damaged: list[Damage], chunks: int | None = None) -> str:
    """One line: the store, its damaged chunks (the first few), and how to repair them."""
    head = "; ".join(d.describe() for d in damaged[:3])
    more = f"; and {len(damaged) - 3} more" if len(damaged) > 3 else ""
    bad = len({d.chunk for d in damaged})
    count = f"{bad} chunk" if chunks is None else f"{bad} of {chunks} chunk"
    plural = "s" if (bad if chunks is None else chunks) != 1 else ""
    return f"dataset {str(path)!r} is damaged ({count}{plural}): {head}{more}; {REPAIR}"


def _chunks_done(group: Any) -> np.ndarray:
    files = _Files.of(group)
    return np.array([files.done(c) for c in range(files.layout.chunks)], dtype=bool)


def _mark_done(group: Any, chunk: int) -> None:
    """Set chunk ``chunk``'s marker: only after all its arrays and its record are written."""
    group[MARKER][chunk] = 1


def _write_record(group: Any, chunk: int) -> None:
    """Record the size and checksum of every file of ``chunk``, as read back from disk."""
    files = _Files.of(group)
    row = b"".join(files.entry(name, chunk) for name in ARRAYS)
    group[INTEGRITY][chunk] = np.frombuffer(row, np.uint8).reshape(len(ARRAYS), _ENTRY)


def _write_chunk(group: Any, layout: Layout, chunk: int, arrays: dict[str, np.ndarray]) -> None:
    """Write a computed chunk's arrays, its record, then its marker (the order makes
    resuming exact: a chunk counts as done only once all of it is on disk)."""
    rows = layout.chunk_slice(chunk)
    for name in ARRAYS:
        group[name][rows] = arrays[name]
    if group.attrs.get("integrity"):  # a store from before records gets none
        _write_record(group, chunk)
    _mark_done(group, chunk)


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
    traj = run_closed_loop(controller, params, state, dyn, k, progress=step_progress)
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
    feats = encode_trajectory(
        pos[:, :k],
        vel[:, :k],
        pred_pos[:, :k],
        pred_vel[:, :k],
        traj.obstacles,
        traj.target,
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


def _config_of(meta: dict[str, Any]) -> RunConfig:
    try:
        return from_dict(RunConfig, meta["config"])
    except (ConfigError, KeyError, TypeError) as exc:
        raise FileFormatError(
            f"the dataset's config cannot be read by this version: {exc}"
        ) from None


def _chunk_job(path: str, chunk: int, cache_dir: str | None = None) -> int:
    """Compute chunk ``chunk`` of the store at ``path`` and write it (worker entry point).

    Everything comes from the store's metadata, so a worker (local process or Ray
    task) computes exactly what the coordinator would. Returns ``chunk``.
    """
    if cache_dir:
        import jax

        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    group, meta = _open_group(Path(path), mode="r+")
    layout = _layout_from_meta(meta)
    arrays = compute_chunk(
        _config_of(meta), chunk, layout.chunk_runs, meta["encoding"], meta["neighbors"]
    )
    _write_chunk(group, layout, chunk, arrays)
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
    layout = _layout(cfg, scen, chunk_runs, neighbors)
    wanted = _metadata(cfg, scen, layout, encoding, neighbors)
    if out.exists() and not out.is_dir():
        raise FileFormatError(f"{str(out)!r} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        group, meta = _open_group(out, mode="r+")
        diffs = _differences(meta, wanted)
        if diffs:
            raise FileFormatError(
                f"{out} was made with a different config ({'; '.join(diffs)}): "
                "use another output folder or the same settings"
            )
        code = [(k, meta.get(k), wanted[k]) for k in ("version", "git_commit")]
        changed = [f"{k} {a} -> {b}" for k, a, b in code if a != b and a and b]
        if changed and not all(_chunks_done(group)):
            # Same config, other code: allowed (the metadata keeps the first), but said.
            print(
                f"neuroflock: note: finishing {out} with other code ({', '.join(changed)})",
                file=sys.stderr,
            )
        return group, meta
    _create_store(out, wanted)
    return _open_group(out, mode="r+")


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
        _import_ray(ray_address)  # fail before any work when Ray is missing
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
    layout = _layout_from_meta(meta)
    files = _Files.of(group)
    _remove_partial_files(out)
    done = _chunks_done(group)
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
        _warn_no_records(out)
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
                _write_chunk(group, layout, c, arrays)
                bar.n = before + runs_of[c]  # exact count after fractional updates
                bar.refresh()


def _run_processes(
    out: Path, pending: list[int], runs_of: dict[int, int], workers: int, bar: Any
) -> None:
    """Chunks over ``workers`` spawned local processes; each writes its own chunks."""
    ctx = multiprocessing.get_context("spawn")  # fork would copy JAX's threads
    cache = _compilation_cache_dir()
    with ProcessPoolExecutor(
        max_workers=min(workers, len(pending)),
        mp_context=ctx,
        initializer=worker_init,
        initargs=(os.getpid(),),
    ) as pool:
        futures = {pool.submit(_chunk_job, str(out), c, cache): c for c in pending}
        try:
            while futures:
                finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                for f in finished:
                    c = futures.pop(f)
                    f.result()  # a worker's exception is raised here
                    bar.update(runs_of[c])
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _import_ray(address: str) -> Any:
    """Import Ray (ImportError -> one-line NeuroflockError)."""
    # Ray's own authentication setting (RAY_AUTH_MODE, or its default) is kept, also
    # for ``local``: with it disabled, anyone who reaches the cluster's ports can run
    # code as this user. Under token authentication (the default of Ray 2.61; 2.52
    # introduced it, off by default) a local ray.init() creates ~/.ray/auth_token.
    try:
        import ray
    except ImportError:
        raise NeuroflockError(
            "--ray needs Ray, which is not installed: pip install 'neuroflock[cluster]'"
        ) from None
    return ray


def _run_ray(
    out: Path, pending: list[int], runs_of: dict[int, int], address: str, workers: int, bar: Any
) -> None:
    """Chunks as Ray tasks (one CPU each); every task writes its own chunk into the store."""
    import logging
    import warnings

    ray = _import_ray(address)
    started = False
    if not ray.is_initialized():
        if address == "local":
            kwargs: dict[str, Any] = {
                "num_cpus": workers if workers > 1 else os.cpu_count() or 1,
                "include_dashboard": False,
            }
        else:
            kwargs = {"address": address}
        try:
            with warnings.catch_warnings():
                # Ray starts its daemons by fork + exec, which JAX warns about needlessly.
                warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
                ray.init(**kwargs, logging_level=logging.WARNING, log_to_driver=False)
        except Exception as exc:
            raise NeuroflockError(
                f"cannot start or reach Ray at {address!r}: {str(exc).splitlines()[0]}"
            ) from None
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


# ----------------------------------------------------------------------------- reading


_WARNED: set[str] = set()


def _warn_no_records(path: Path) -> None:
    """Say once per process and store that it has no integrity records."""
    if str(path) in _WARNED:
        return
    _WARNED.add(str(path))
    print(
        f"neuroflock: warning: {path} has no integrity records (written before they "
        "existed): missing or truncated chunk files are found, altered bytes are not; "
        "for a checked store, run the same generate command with a new --out",
        file=sys.stderr,
    )


def _rows_of(key: Any, runs: int) -> np.ndarray:
    """The store rows (runs) that indexing an ``(R, ...)`` array with ``key`` reads."""
    first = (key[0] if key else slice(None)) if isinstance(key, tuple) else key
    if first is Ellipsis or first is None:
        return np.arange(runs)
    if isinstance(first, slice):
        return np.arange(runs)[first]
    if isinstance(first, int | np.integer):
        i = int(first)
        return np.array([i % runs] if -runs <= i < runs else [], int)  # zarr raises
    try:
        return np.arange(runs)[np.asarray(first)].ravel()
    except (IndexError, ValueError, TypeError):
        return np.arange(runs)  # a selector zarr may still accept: check every run


class StoreArray:
    """One array of a store, read through its integrity checks.

    Indexed like the zarr array it wraps (``a[:]``, ``a[2:5]``, ``a[:, k]``), it gives
    NumPy arrays; before zarr decodes anything, the files of the chunks the index
    touches are checked (a done chunk against its integrity record, once per
    :class:`Dataset`), and a damaged one is a :class:`FileFormatError` naming the
    store, the array, the chunk and its runs.
    """

    def __init__(self, name: str, array: Any, owner: Dataset) -> None:
        self.name = name
        self._array = array
        self._owner = owner

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self._array.shape)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self._array.dtype)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def chunks(self) -> tuple[int, ...]:
        return tuple(self._array.chunks)

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"StoreArray({self.name!r}, shape={self.shape}, dtype={self.dtype})"

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        a = self[...]
        return a if dtype is None else a.astype(dtype)

    def __getitem__(self, key: Any) -> np.ndarray:
        lay = self._owner.layout
        chunks = np.unique(_rows_of(key, lay.runs) // lay.chunk_runs)
        for c in chunks:
            self._owner._check_file(self.name, int(c))
        try:
            return np.asarray(self._array[key])
        except (IndexError, TypeError):
            raise  # a bad index, as NumPy says it
        except Exception as exc:  # the decoder's own error, for a file damaged meanwhile
            ends = (int(chunks[0]), int(chunks[-1])) if chunks.size else (0, 0)
            a, b = (lay.chunk_slice(c) for c in ends)
            bad = Damage(self.name, ends[0], (a.start, b.stop - 1), f"cannot be decoded ({exc})")
            raise FileFormatError(damage_message(self._owner.path, [bad])) from None


class Dataset:
    """A dataset store opened for reading (see the module docstring for its layout).

    Array attributes are :class:`StoreArray` views of the store (index them, e.g.
    ``ds.features[:]`` or ``ds.features[0:10]``, to get NumPy float32); the files of
    the chunks read are checked first (a damaged one: FileFormatError). Runs of
    unfinished chunks read NaN (or what a killed run wrote of them).

    - ``features`` ``(R, K, n, F)``: the encoder's output at the start of step k;
    - ``labels`` ``(R, K, n, d)``: CMPC's bounded acceleration at step k;
    - ``pos``, ``vel`` ``(R, K+1, n, d)``; ``pred_pos``, ``pred_vel`` ``(R, K+1, P, d)``;
    - ``obstacles`` ``(R, M, 6)``; ``target`` ``(R, d)``;
    - ``meta``: the metadata dict (config, seeds, encoding, counts, ...).
    """

    def __init__(self, path: Path, group: Any, meta: dict[str, Any]) -> None:
        self.path = path
        self.meta = meta
        self._group = group
        self.layout = _layout_from_meta(meta)
        self._files = _Files(Path(path), group, meta)
        self._verified: set[tuple[str, int]] = set()  # (array, chunk) checked in full
        self.features = StoreArray("features", group["features"], self)
        self.labels = StoreArray("labels", group["labels"], self)
        self.pos = StoreArray("pos", group["pos"], self)
        self.vel = StoreArray("vel", group["vel"], self)
        self.pred_pos = StoreArray("pred_pos", group["pred_pos"], self)
        self.pred_vel = StoreArray("pred_vel", group["pred_vel"], self)
        self.obstacles = StoreArray("obstacles", group["obstacles"], self)
        self.target = StoreArray("target", group["target"], self)
        if not self._files.checksums:
            _warn_no_records(self.path)
        # Recorded by training as the data's identity (model.json provenance). It is
        # provenance, not a check: a damaged marker or record leaves it None, and the
        # reads that need those bytes name the damage (verify, chunk reads). Why it is
        # None is said (a warning) and kept (``fingerprint_error``, which training
        # records beside it): a missing fingerprint is never a silent one.
        extra: dict[str, Any] = {}
        try:
            fingerprint: str | None = self.fingerprint()
        except Exception as exc:  # any damage: the reads that need the bytes raise
            fingerprint = None
            extra["fingerprint_error"] = f"{type(exc).__name__}: {exc}"
            print(
                f"neuroflock: warning: cannot fingerprint {path} "
                f"({extra['fingerprint_error']}): a model trained on it records no "
                "dataset fingerprint; `neuroflock dataset info STORE --verify` names the damage",
                file=sys.stderr,
            )
        self.meta = {**meta, "fingerprint": fingerprint, **extra}

    def _check_file(self, name: str, chunk: int) -> None:
        """FileFormatError unless ``name``'s file of ``chunk`` is safe to decode."""
        if (name, chunk) in self._verified:
            return
        done = self._files.done(chunk)
        why = self._files.check(name, chunk, done=done, full=True)
        if why is not None:
            bad = Damage(name, chunk, self._files.runs(chunk), why)
            raise FileFormatError(damage_message(self.path, [bad]))
        if done and self._files.checksums:
            self._verified.add((name, chunk))  # unfinished chunks may still change

    def fingerprint(self) -> str:
        """A hex BLAKE2b-256 of the store's identity: its config and every chunk's record.

        Two stores with the same fingerprint hold the same bytes (each chunk record is
        the size and checksum of every array file of the chunk); reading it costs
        (chunks, arrays, 40) bytes, not the data. A store from before the records gets a
        fingerprint of its config and done marks only, prefixed ``config-only:``.
        """
        h = hashlib.blake2b(digest_size=32)
        h.update(json.dumps(_plain(self.meta.get("config")), sort_keys=True).encode())
        h.update(np.asarray(self._group[MARKER][:], np.uint8).tobytes())
        if not self._files.checksums:
            return "config-only:" + h.hexdigest()
        h.update(np.asarray(self._group[INTEGRITY][:], np.uint8).tobytes())
        return h.hexdigest()

    def verify(self, full: bool = True) -> list[Damage]:
        """Check every done chunk's files: ``full`` sizes and checksums, else sizes.

        Returns one :class:`Damage` per damaged file (empty: all intact). In a store
        without records (``checksums`` False) only missing or truncated files count.
        """
        return self._files.damage([int(c) for c in np.flatnonzero(self.chunks_done)], full=full)

    @property
    def checksums(self) -> bool:
        """Whether the store has integrity records (written since they exist)."""
        return self._files.checksums

    def __repr__(self) -> str:
        c = self.meta["counts"]
        return (
            f"Dataset({str(self.path)!r}, {self.meta['scenario']}, {c['runs']} runs x "
            f"{c['control_steps']} steps x {c['agents']} agents, {self.meta['encoding']}, "
            f"{'complete' if self.complete else 'incomplete'})"
        )

    @property
    def config(self) -> RunConfig:
        """The RunConfig the data was generated with.

        A store never makes neuroflock import code: a scenario of one's own must be
        registered first (``--scenario-module``), or this is a :class:`ConfigError`.
        (Generate's own workers do import the module its coordinator was given.)
        """
        cfg = _config_of(self.meta)
        s = cfg.scenario
        if s.module and s.name not in scenario_names():
            raise ConfigError(
                f"the dataset's scenario {s.name!r} is not registered: pass "
                f"--scenario-module with the file that defines it (the data was made with "
                f"{s.module!r})"
            )
        return cfg

    @property
    def encoding(self) -> str:
        return str(self.meta["encoding"])

    @property
    def scenario(self) -> Scenario:
        return scenario_of(self.config)

    @property
    def seeds(self) -> list[tuple[int, int]]:
        """Every initial state's ``(seed, run)`` pair (evaluation refuses these)."""
        s = self.meta["seeds"]
        return [(int(s["seed"]), int(r)) for r in s["runs"]]

    @property
    def chunks_done(self) -> np.ndarray:
        """``(C,)`` bool: which chunks of runs are completely written."""
        files = self._files
        return np.array([files.done(c) for c in range(self.layout.chunks)], dtype=bool)

    @property
    def runs_done(self) -> np.ndarray:
        """``(R,)`` bool: which runs are completely written."""
        return np.repeat(self.chunks_done, self.layout.chunk_runs)[: self.layout.runs]

    @property
    def complete(self) -> bool:
        """True once every chunk is written."""
        return bool(self.chunks_done.all())

    def load_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """All finished samples flattened: features ``(N, F)`` and labels ``(N, d)``."""
        xs, ys = [], []
        for c in np.flatnonzero(self.chunks_done):
            rows = self.layout.chunk_slice(int(c))
            xs.append(np.asarray(self.features[rows]).reshape(-1, self.layout.features))
            ys.append(np.asarray(self.labels[rows]).reshape(-1, self.layout.dim))
        if not xs:
            return (
                np.zeros((0, self.layout.features), np.float32),
                np.zeros((0, self.layout.dim), np.float32),
            )
        return np.concatenate(xs), np.concatenate(ys)

    def encode(
        self,
        encoding: str,
        runs: slice | None = None,
        *,
        neighbors: int = 0,
        radius: float = 10.0,
    ) -> np.ndarray:
        """Recompute the features of ``runs`` with another ``encoding``: ``(r, K, n, F)``.

        ``neighbors``: the slots N (or the token cap K of ``tokens``; 0: the store's N);
        ``radius``: the sensing radius of ``tokens``.
        """
        if encoding not in ENCODINGS:
            raise ConfigError(f"unknown encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
        rows = runs if runs is not None else slice(None)
        k = self.layout.control_steps
        feats = encode_trajectory(
            np.asarray(self.pos[rows])[:, :k],
            np.asarray(self.vel[rows])[:, :k],
            np.asarray(self.pred_pos[rows])[:, :k],
            np.asarray(self.pred_vel[rows])[:, :k],
            np.asarray(self.obstacles[rows]),
            np.asarray(self.target[rows]),
            scenario=self.scenario,
            encoding=encoding,
            neighbors=int(neighbors or self.meta["neighbors"]),
            radius=float(radius),
        )
        return np.asarray(feats)

    def label_stats(self) -> dict[str, Any]:
        """Per-component mean, SD, min, max of the finished labels, and the fraction of
        samples at the amax bound (|a| within 1e-4 relative of amax)."""
        d, amax = self.layout.dim, float(self.meta["amax"])
        n = 0
        s1, s2 = np.zeros(d), np.zeros(d)
        lo, hi = np.full(d, np.inf), np.full(d, -np.inf)
        at_bound = 0
        for c in np.flatnonzero(self.chunks_done):
            y = np.asarray(self.labels[self.layout.chunk_slice(int(c))], np.float64).reshape(-1, d)
            if not np.isfinite(y).all():
                # Never a mean of NaN: a done chunk's labels are all written and bounded.
                nan = int((~np.isfinite(y)).any(axis=1).sum())
                why = f"NaN or infinite labels in {nan} of {len(y)} samples of a done chunk"
                bad = Damage("labels", int(c), self._files.runs(int(c)), why)
                raise FileFormatError(damage_message(self.path, [bad]))
            n += len(y)
            s1 += y.sum(axis=0)
            s2 += (y * y).sum(axis=0)
            lo, hi = np.minimum(lo, y.min(axis=0)), np.maximum(hi, y.max(axis=0))
            at_bound += int(np.sum(np.linalg.norm(y, axis=1) >= amax * (1 - 1e-4)))
        if n == 0:
            return {"samples": 0}
        mean = s1 / n
        sd = np.sqrt(np.maximum(s2 / n - mean * mean, 0.0))
        return {
            "samples": n,
            "mean": mean.tolist(),
            "sd": sd.tolist(),
            "min": lo.tolist(),
            "max": hi.tolist(),
            "amax": amax,
            "at_bound_fraction": at_bound / n,
        }

    def info(self) -> dict[str, Any]:
        """Counts, shapes, config summary, seeds, encoding and label statistics.

        Checks the sizes of every done chunk's files first (FileFormatError naming the
        damaged chunks); :meth:`verify` also compares their checksums.
        """
        damaged = self.verify(full=False)
        if damaged:
            raise FileFormatError(damage_message(self.path, damaged, self.layout.chunks))
        m, lay = self.meta, self.layout
        done = self.chunks_done
        runs_done = int(self.runs_done.sum())
        cfg = m["config"]
        cm = cfg.get("cmpc", {})
        seeds = m["seeds"]
        return {
            "path": str(self.path),
            "format": m["format"],
            "version": m.get("version"),
            "git_commit": m.get("git_commit"),
            "scenario": m["scenario"],
            "encoding": m["encoding"],
            "neighbors": m["neighbors"],
            "feature_size": m["feature_size"],
            "predator_model": m.get("predator_model"),
            "complete": bool(done.all()),
            "counts": {
                **m["counts"],
                "chunks_done": int(done.sum()),
                "runs_done": runs_done,
                "samples_done": runs_done * lay.control_steps * lay.agents,
            },
            "shapes": {name: list(s) for name, s in lay.shapes().items()},
            "config": {
                "scenario": cfg["scenario"]["name"],
                "agents": cfg["scenario"]["agents"],
                "obstacles": cfg["scenario"]["obstacles"] if lay.obstacles else 0,
                "time": cfg["time"],
                "dt": cfg["plant"]["dt"],
                "eta": cfg["plant"]["eta"],
                "vmax": cfg["plant"]["vmax"],
                "amax": cfg["plant"]["amax"],
                "cmpc": {
                    k: cm[k]
                    for k in (
                        "horizon",
                        "iterations",
                        "rule",
                        "step",
                        "omega",
                        "r",
                        "penalty_form",
                        "predator_model",
                    )
                    if k in cm
                },
            },
            "seeds": {
                "seed": seeds["seed"],
                "first_run": seeds["runs"][0] if seeds["runs"] else None,
                "last_run": seeds["runs"][-1] if seeds["runs"] else None,
                "runs": len(seeds["runs"]),
            },
            "integrity": m.get("integrity"),
            "labels": self.label_stats(),
        }


def open_dataset(path: str | Path) -> Dataset:
    """Open the dataset store at ``path`` for reading.

    Raises FileFormatError when ``path`` is missing, not a neuroflock dataset, or damaged.
    """
    path = Path(path)
    group, meta = _open_group(path, mode="r")
    return Dataset(path, group, meta)
