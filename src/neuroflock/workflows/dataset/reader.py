"""Reading a store: :func:`open_dataset` and the :class:`Dataset` it returns, every
read checked against the integrity records first.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.learning.features import ENCODINGS, ControlSteps, encode_trajectory
from neuroflock.scenarios import Scenario, scenario_names, scenario_of
from neuroflock.workflows.dataset.integrity import (
    ChunkFiles,
    Damage,
    damage_message,
    warn_no_records,
)
from neuroflock.workflows.dataset.layout import (
    INTEGRITY,
    MARKER,
    config_of,
    layout_from_meta,
    plain,
)
from neuroflock.workflows.dataset.store import open_group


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
        self.layout = layout_from_meta(meta)
        self._files = ChunkFiles(Path(path), group, meta)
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
            warn_no_records(self.path)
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
        h.update(json.dumps(plain(self.meta.get("config")), sort_keys=True).encode())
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
        cfg = config_of(self.meta)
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
        steps = ControlSteps(
            np.asarray(self.pos[rows])[:, :k],
            np.asarray(self.vel[rows])[:, :k],
            np.asarray(self.pred_pos[rows])[:, :k],
            np.asarray(self.pred_vel[rows])[:, :k],
            np.asarray(self.obstacles[rows]),
            np.asarray(self.target[rows]),
        )
        feats = encode_trajectory(
            steps,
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
    group, meta = open_group(path, mode="r")
    return Dataset(path, group, meta)
