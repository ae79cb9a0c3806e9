"""Rough size and time estimates of a run, checked before any work starts.

A closed loop keeps every time step of every flock in memory until it ends
(:func:`neuroflock.simulation.run_closed_loop`), so a request like ``--time 1e9`` or
``--agents 1000000000`` would grow towards an out-of-memory kill, and a centralised MPC
of thousands of agents runs for hours. :func:`run_estimate` gives an upper-bound
estimate of a run's peak memory, of the bytes it writes and a rough CPU time;
:func:`check_memory` refuses a request whose memory exceeds what the machine has
(:func:`available_memory`) and :func:`long_run_warning` words a one-line warning for
one that will obviously take long.

The numbers are deliberately coarse: memory counts the float32 arrays that dominate
(trajectories, the MPCs' pair arrays) times the copies the runner makes; time is
calibrated on a 2-core CPU (CMPC about 2.6 s per control step at 2000 agents) and is
only good to a factor of a few. Both only guard against requests that are off by
orders of magnitude.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError

FLOAT_BYTES = 4
"""Trajectories and controller arrays are float32."""
COPIES = 3
"""Peak copies of a trajectory while the runner assembles it (device chunks, their
concatenation, the per-time-step arrays): measured 2.5 at 1000 agents x 8 runs."""
RUNTIME_BYTES = 512 * 2**20
"""The Python/JAX process itself (about 400 MB resident before any array)."""
MPC_PAIR_ARRAYS = 8
"""CMPC's working set in ``(T, B, n, n)`` float32 arrays (offsets per dimension, squared
distances, masks, gradient pieces; about 5 measured at 1000 agents)."""
DMPC_SLOT_ARRAYS = 16
"""DMPC's working set in ``(T, B, n, S)`` float32 arrays over its S neighbour slots."""
DENSE_KNN_MAX = 1024
"""Flocks up to this size find neighbours through a dense ``(B, n, n)`` distance matrix
(:data:`neuroflock.spatial.neighbors.DENSE_MAX`); larger ones through equal-count strips,
O(n k) (docs/scaling.md)."""
CMPC_LIST_FROM = 128
"""CMPC runs its pair terms over neighbour lists from this many agents on
(:data:`neuroflock.controllers.mpc.SPARSE_FROM`; core may not import controllers, a
test keeps the two equal)."""
CMPC_LIST_SLOTS = 32
"""Slots per agent of those lists (:data:`neuroflock.controllers.mpc.PAIR_SLOTS`)."""
LONG_SECONDS = 600.0
"""A request estimated to run longer than this (on a CPU) gets a warning."""

# Seconds per flock and control step on a 2-core CPU (studies of ``step_time_ms``):
# CMPC 25 ms at 300 agents and 2.6 s at 2000 (n^2 per iteration, memory bound at the
# top: the larger constant is kept); DMPC 28 ms at 400 agents with 24 slots; Reynolds
# 12 ms at 1000 and 0.33 s at 20000 agents. The MPCs scale with iterations x horizon
# (defaults 25 x 6 = 150).
_CMPC_PAIR_SECONDS = 6.5e-7
# CMPC on neighbour lists (docs/mpc.md "Large flocks"): 46-99 ms per control step at
# 1000 agents x 32 slots under load, so about 3e-6 s per agent-slot (the larger figure
# kept), plus the once-per-step dense list build (about 4 ms at 1000 agents).
_CMPC_SLOT_SECONDS = 3e-6
_CMPC_BUILD_PAIR_SECONDS = 4e-9
_DMPC_AGENT_SECONDS = 7e-5
_LOCAL_AGENT_SECONDS = 2e-5
_QUAD_SUBSTEP_SECONDS = 2e-8
"""Rough seconds of one quadrotor inner step (PID + RK4) per agent, vectorised."""
_DEFAULT_ITERATION_HORIZON = 150.0


@dataclass(frozen=True)
class Estimate:
    """A request's peak memory, written bytes and rough CPU seconds."""

    memory: int
    """Peak resident bytes (including :data:`RUNTIME_BYTES`)."""
    disk: int
    """Bytes written (uncompressed arrays: an upper bound)."""
    seconds: float
    """Rough wall-clock seconds on a 2-core CPU."""
    step_seconds: float
    """Rough seconds per control step of the slowest run."""
    what: str
    """The request in words, e.g. ``cmpc, 1 run x 2000 agents x 334 control steps``."""
    kept: int = 0
    """Bytes still held once the request is done (its trajectory, when a caller keeps
    the result while running the next one)."""


def fmt_bytes(n: float) -> str:
    """``n`` bytes in words: ``512 B``, ``3.2 MB``, ``4.8 TB`` (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} PB"  # pragma: no cover - the loop returns


def fmt_seconds(s: float) -> str:
    """``s`` seconds in words: ``40 s``, ``15 minutes``, ``3.5 hours``, ``12 days``."""
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} minutes"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} hours"
    if s < 2 * 365 * 86400:
        return f"{s / 86400:.0f} days"
    return f"{s / (365 * 86400):.3g} years"


def _held_states(cfg: RunConfig, written: bool) -> tuple[int, int]:
    """States and acceleration steps per run that a run holds (``written`` False: the
    runner's, which keeps every control step for the metrics) or writes (its record)."""
    k, eta = cfg.control_steps, cfg.plant.eta
    s = k * eta
    rec = cfg.record
    if written and rec.final_only:
        return 2, 1
    every = rec.every if not rec.final_only else eta
    if every == 1:
        return s + 1, k
    if written:
        lcm = math.lcm(every, eta) // eta  # control steps between kept accelerations
        return s // every + 1 + (s % every != 0), -(-k // lcm)
    return s // every + k - s // math.lcm(every, eta) + 1, k


def trajectory_bytes(
    cfg: RunConfig, dim: int, runs: int | None = None, *, written: bool = False
) -> int:
    """Bytes of one run's :class:`~neuroflock.core.trajectory.Trajectory` arrays.

    ``pos`` and ``vel`` at every time step ``(B, S+1, n, d)``, ``acc`` at every control
    step ``(B, K, n, d)`` and the predator's ``(B, S+1, 1, d)`` twice, thinned as
    ``cfg.record`` says: in memory the runner keeps every control step as well
    (``written`` False), the file only the record; ``runs`` replaces ``cfg.runs`` (a
    chunk of a dataset).
    """
    b = cfg.runs if runs is None else runs
    states, accs = _held_states(cfg, written)
    n = cfg.scenario.agents
    per_run = (2 * states * n + accs * n + 2 * states) * dim
    return b * per_run * FLOAT_BYTES


def controller_bytes(cfg: RunConfig, flocks: int | None = None) -> int:
    """Working set of ``cfg.controller``'s control step over ``flocks`` flocks (bytes)."""
    b = cfg.runs if flocks is None else flocks
    n = cfg.scenario.agents
    knn = b * n * min(n, DENSE_KNN_MAX) * FLOAT_BYTES * 2
    if cfg.controller == "cmpc":
        if n >= CMPC_LIST_FROM:
            # (T, B, n, K) list arrays, plus the list build's (B, n, n) pair test.
            lists = MPC_PAIR_ARRAYS * cfg.cmpc.horizon * b * n * CMPC_LIST_SLOTS
            return (lists + 2 * b * n * n) * FLOAT_BYTES
        return MPC_PAIR_ARRAYS * cfg.cmpc.horizon * b * n * n * FLOAT_BYTES
    if cfg.controller == "dmpc":
        m = cfg.dmpc
        slots = max(1, min(max(m.max_neighbors, m.neighbors), n - 1))
        return DMPC_SLOT_ARRAYS * m.horizon * b * n * slots * FLOAT_BYTES + knn
    return knn


def step_seconds(cfg: RunConfig, flocks: int | None = None) -> float:
    """Rough CPU seconds of one control step of ``cfg.controller`` over ``flocks`` flocks."""
    b = cfg.runs if flocks is None else flocks
    n = cfg.scenario.agents
    plant = 0.0
    if cfg.plant.kind == "quadrotor":
        # eta time steps of quad.substeps PID + RK4 inner steps per agent.
        plant = b * n * cfg.plant.eta * cfg.plant.quad.substeps * _QUAD_SUBSTEP_SECONDS
    return plant + _controller_seconds(cfg, b, n)


def _controller_seconds(cfg: RunConfig, b: int, n: int) -> float:
    if cfg.controller in ("cmpc", "dmpc"):
        m = cfg.cmpc if cfg.controller == "cmpc" else cfg.dmpc
        work = m.iterations * m.horizon / _DEFAULT_ITERATION_HORIZON
        if cfg.controller == "cmpc":
            if n >= CMPC_LIST_FROM:
                slots = work * _CMPC_SLOT_SECONDS * n * CMPC_LIST_SLOTS
                return b * (slots + _CMPC_BUILD_PAIR_SECONDS * n * n)
            return b * work * _CMPC_PAIR_SECONDS * n * n
        slots = max(1, min(max(m.max_neighbors, m.neighbors), n - 1))
        return b * work * _DMPC_AGENT_SECONDS * n * slots / 24.0
    return b * _LOCAL_AGENT_SECONDS * n


def run_estimate(
    cfg: RunConfig, dim: int, *, runs: int | None = None, extra_disk: int = 0
) -> Estimate:
    """The estimate of one closed loop of ``cfg`` in ``dim`` dimensions.

    ``runs`` replaces ``cfg.runs`` (flocks simulated side by side); ``extra_disk`` adds
    bytes written beside the trajectory (figures, animations).
    """
    b = cfg.runs if runs is None else runs
    traj = trajectory_bytes(cfg, dim, b)
    step = step_seconds(cfg, b)
    return Estimate(
        memory=RUNTIME_BYTES + COPIES * traj + controller_bytes(cfg, b),
        disk=trajectory_bytes(cfg, dim, b, written=True) + 64 * 1024 + extra_disk,
        seconds=step * cfg.control_steps,
        step_seconds=step,
        what=(
            f"{cfg.controller}, {b} run{'s' if b != 1 else ''} x {cfg.scenario.agents} "
            f"agents x {cfg.control_steps} control steps"
        ),
        kept=traj,
    )


def sequence_estimate(
    ests: Sequence[Estimate], what: str, *, keep_results: bool, extra_disk: int = 0
) -> Estimate:
    """Requests run one after another (an evaluation's controllers).

    ``keep_results``: every finished trajectory stays in memory while the next runs
    (:func:`neuroflock.workflows.evaluate.evaluate` keeps them for its statistics).
    """
    if not ests:
        return Estimate(RUNTIME_BYTES, extra_disk, 0.0, 0.0, what)
    kept = sum(e.kept for e in ests) if keep_results else 0
    # The largest run at its peak, plus what the others left behind.
    peak = max(e.memory + kept - (e.kept if keep_results else 0) for e in ests)
    return Estimate(
        memory=peak,
        disk=sum(e.disk for e in ests) + extra_disk,
        seconds=sum(e.seconds for e in ests),
        step_seconds=max(e.step_seconds for e in ests),
        what=what,
        kept=kept,
    )


def _meminfo_available(path: Path = Path("/proc/meminfo")) -> int | None:
    try:
        for line in path.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_available(root: Path = Path("/sys/fs/cgroup")) -> int | None:
    # A container's limit is lower than the machine's free memory: cgroup v2 first,
    # then v1. "max" (or v1's huge sentinel) means no limit.
    for limit, usage in (
        ("memory.max", "memory.current"),
        ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes"),
    ):
        try:
            text = (root / limit).read_text().strip()
            if text == "max":
                return None
            cap = int(text)
            if cap >= 2**60:
                return None
            return max(0, cap - int((root / usage).read_text().strip()))
        except (OSError, ValueError):
            continue
    return None


def available_memory() -> int | None:
    """Bytes a new allocation can use now: the smaller of the machine's available
    memory (``/proc/meminfo`` MemAvailable, else ``os.sysconf``) and a cgroup limit's
    headroom; None when neither can be read (then nothing is refused)."""
    found = _meminfo_available()
    if found is None:
        try:
            found = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, ValueError, OSError):
            found = None
    group = _cgroup_available()
    values = [v for v in (found, group) if v is not None]
    return min(values) if values else None


def check_memory(est: Estimate, available: int | None = None) -> None:
    """ConfigError (one line) when ``est`` needs more memory than is available.

    ``available``: bytes (default :func:`available_memory`; None: no check).
    """
    avail = available_memory() if available is None else available
    if avail is None or est.memory <= avail:
        return
    raise ConfigError(
        f"{est.what} needs about {fmt_bytes(est.memory)} of memory, more than the "
        f"{fmt_bytes(avail)} available: use fewer agents or runs, or a shorter --time "
        "(or keep less of the trajectory: --set record.every=3 or record.final_only=true)"
    )


def long_run_warning(est: Estimate, limit: float = LONG_SECONDS) -> str | None:
    """A one-line warning when ``est`` will obviously take long on a CPU, else None."""
    if not est.seconds > limit:
        return None
    return (
        f"neuroflock: warning: {est.what} may take about {fmt_seconds(est.seconds)} on a "
        f"CPU (about {est.step_seconds:.2g} s per control step, a rough estimate); "
        "fewer agents or runs, or a shorter --time, run faster"
    )
