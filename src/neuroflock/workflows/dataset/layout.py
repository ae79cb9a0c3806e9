"""A store's layout and metadata: its arrays, their shapes, and what the metadata records.

Everything here is computed from a config or read from a store's attributes; nothing
reads or writes array data.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from neuroflock.core.config import RunConfig, from_dict, run_identity
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.version import __version__, git_commit
from neuroflock.learning.features import feature_names, feature_size
from neuroflock.scenarios import Scenario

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
DIGEST = 32
ENTRY = 8 + DIGEST  # uint64 little-endian file size, then the file's digest
ABSENT = 2**64 - 1  # the size recorded for a chunk that zarr stored no file for
BLOSC_HEADER = 16  # c-blosc frame header; bytes 12..16 hold the frame's total size
REPAIR = "run the same generate command again to regenerate the damaged chunks"
LABEL = "bounded CMPC acceleration applied at control step k (Trajectory.acc[:, k])"
DIMS = {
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


def layout_of(cfg: RunConfig, scenario: Scenario, chunk_runs: int, neighbors: int) -> Layout:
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


def layout_from_meta(meta: dict[str, Any]) -> Layout:
    return Layout(**meta["layout"])


# ----------------------------------------------------------------------------- metadata


def plain(data: Any) -> Any:
    """``data`` as JSON would give it back (tuples become lists)."""
    return json.loads(json.dumps(data))


def store_metadata(
    cfg: RunConfig, scenario: Scenario, layout: Layout, encoding: str, neighbors: int
) -> dict[str, Any]:
    first = cfg.first_run
    return plain(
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


def differences(stored: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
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


def config_of(meta: dict[str, Any]) -> RunConfig:
    try:
        return from_dict(RunConfig, meta["config"])
    except (ConfigError, KeyError, TypeError) as exc:
        raise FileFormatError(
            f"the dataset's config cannot be read by this version: {exc}"
        ) from None
