"""Reproduce's stage machinery: a stage is a folder, a spec and its work.

:func:`run_stage` skips a stage whose ``stage.json`` records the same spec as done and
keeps an interrupted one's folder so that its work resumes; :class:`Stages` counts and
times them and runs :class:`StageJob` lists side by side through
:func:`neuroflock.workflows.pool.run_jobs`; :class:`WallClock` keeps an invocation's
wall time in ``wall.json``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuroflock.core.io import write_json
from neuroflock.core.version import __version__
from neuroflock.workflows.pool import run_jobs

WALL_FILE = "wall.json"
"""In a reproduce folder: the wall time of every invocation that wrote into it."""


def spec_hash(spec: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()


def run_stage(
    folder: Path,
    spec: dict[str, Any],
    work: Callable[[Path], None],
    log: Callable[[str], None],
    resumable: tuple[str, ...] = (),
) -> bool:
    """Run ``work(folder)`` unless ``folder/stage.json`` records the same spec as done.

    A folder left by a stage with another spec is cleared first; one left by an
    interrupted stage with the same spec is kept, so generation and training resume.
    So is a folder whose spec differs only in the ``resumable`` keys (work that picks
    up what it finds, as DAgger's kept rounds when only their number changes).
    Returns True if the stage ran.
    """
    marker = folder / "stage.json"
    h = spec_hash(spec)
    base = spec_hash({k: v for k, v in spec.items() if k not in resumable})
    if marker.exists():
        done = _read_marker(marker, log)
        if done.get("hash") == h:
            log(f"skip {folder.name}: done with the same config")
            return False
        if done.get("base") != base:
            shutil.rmtree(folder)
    started = folder / "stage-started.json"
    if started.exists() and _read_marker(started, log).get("base") != base:
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(started, {"hash": h, "base": base})
    t0 = time.perf_counter()
    work(folder)
    write_json(
        marker,
        {
            "hash": h,
            "base": base,
            "spec": spec,
            "seconds": time.perf_counter() - t0,
            "version": __version__,
        },
    )
    return True


def _read_marker(path: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """A stage marker's content; {} (the stage reruns from scratch) when it cannot be
    read, and ``log`` says so: a damaged marker is never taken as done in silence."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        log(f"{path} unreadable ({type(exc).__name__}: {exc}): the stage runs again")
        return {}
    if not isinstance(doc, dict):
        log(f"{path} unreadable (a JSON {type(doc).__name__}): the stage runs again")
        return {}
    return doc


class Stages:
    """:func:`run_stage` with a counter and timings: ``[3/14] eval/basic`` when a stage
    starts, ``[3/14] eval/basic: done in 42 s (6.1 min so far)`` when it ends.

    ``total`` is the number of stages the run plans (:func:`planned_stages`).
    """

    def __init__(self, total: int, say: Callable[[str], None], executor: Any = None) -> None:
        self.total = total
        self.say = say
        self.done = 0
        self.t0 = time.perf_counter()
        self.executor = executor
        """A started :class:`~.cluster.RayExecutor`, or None (local)."""

    def __call__(
        self,
        folder: Path,
        spec: dict[str, Any],
        work: Callable[[Path], None],
        resumable: tuple[str, ...] = (),
    ) -> bool:
        """Run one stage as :func:`run_stage` does; returns whether it ran."""
        head = self._count(f"{folder.parent.name}/{folder.name}")
        self.say(head)
        t = time.perf_counter()
        if (
            self.executor is not None
            and spec.get("stage") != "data"
            and not stage_done(folder, spec)
        ):
            # On Ray a stage is a task; a data stage stays here and spreads its chunks.
            ran, _ = self.executor.run_one(StageJob(folder, spec, work, resumable))
        else:
            ran = run_stage(folder, spec, work, self.say, resumable)
        self._ended(head, ran, time.perf_counter() - t)
        return ran

    def _count(self, name: str) -> str:
        """Count one more stage; its head, ``[k/n] NAME``."""
        self.done += 1
        return f"[{self.done}/{max(self.total, self.done)}] {name}"

    def _ended(self, head: str, ran: bool, seconds: float) -> None:
        so_far = (time.perf_counter() - self.t0) / 60
        self.say(
            f"{head}: {'done' if ran else 'skipped'} in {seconds:.0f} s ({so_far:.1f} min so far)"
        )

    def run_all(self, jobs: list[StageJob], workers: int) -> None:
        """Run ``jobs``, ``workers`` at a time in spawned processes (one: here, in
        order). Stages already done are skipped here, without a process."""
        todo = []
        for job in jobs:
            if stage_done(job.folder, job.spec):
                self(job.folder, job.spec, job.work, job.resumable)  # says skipped
            else:
                todo.append(job)

        def done(name: str, result: tuple[bool, float]) -> None:
            self._ended(self._count(name), *result)

        if self.executor is not None and todo:
            # On Ray every stage is a task; the timed ones (step times) one at a time.
            alone = any(job.spec.get("timed") for job in todo)
            n = len(todo)
            self.say(f"{n} stage{'s' * (n != 1)} on Ray: {', '.join(j.name for j in todo)}")
            self.executor.run(todo, done, one_at_a_time=alone)
            return
        if workers == 1 or len(todo) <= 1:
            for job in todo:
                self(job.folder, job.spec, job.work, job.resumable)
            return
        names = [job.name for job in todo]
        self.say(f"{len(todo)} stages, {min(workers, len(todo))} at a time: {', '.join(names)}")
        run_jobs([(job.name, job) for job in todo], workers, done)


@dataclass(frozen=True)
class StageJob:
    """A stage that can run in another process: :func:`run_stage` of ``folder``, ``spec``
    and ``work`` (picklable: a module-level function or a partial of one)."""

    folder: Path
    spec: dict[str, Any]
    work: Callable[[Path], None]
    resumable: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        """``PARENT/FOLDER``, e.g. ``models/basic-dnn-s0``."""
        return f"{self.folder.parent.name}/{self.folder.name}"

    def __call__(self) -> tuple[bool, float]:
        """Run the stage; (whether it ran, its seconds)."""
        t = time.perf_counter()
        ran = run_stage(self.folder, self.spec, self.work, _say, self.resumable)
        return ran, time.perf_counter() - t


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def stage_done(folder: Path, spec: dict[str, Any]) -> bool:
    """Whether ``folder/stage.json`` records ``spec`` as done (:func:`run_stage` would
    skip it)."""
    try:
        return json.loads((folder / "stage.json").read_text()).get("hash") == spec_hash(spec)
    except (OSError, ValueError, AttributeError):
        return False


class WallClock:
    """The wall time of a reproduce invocation, kept in ``path`` (``wall.json``) beside
    every earlier invocation's: rewritten every ``every`` seconds while it runs, so a
    killed invocation counts up to its last write, and once more when it ends.
    """

    def __init__(self, path: Path, workers: int, every: float = 30.0) -> None:
        self.path = path
        self.workers = workers
        self.every = every
        self.t0 = time.perf_counter()
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def earlier(self) -> list[dict[str, Any]]:
        """The invocations recorded before this one (none if the file is unreadable)."""
        try:
            entries = json.loads(self.path.read_text())["invocations"]
        except (OSError, ValueError, KeyError, TypeError):
            return []
        return [e for e in entries if isinstance(e, dict) and e.get("started") != self.started]

    def write(self, finished: bool = False) -> None:
        """Record this invocation's seconds so far."""
        entry = {
            "started": self.started,
            "seconds": round(time.perf_counter() - self.t0, 1),
            "finished": finished,
            "workers": self.workers,
            "version": __version__,
        }
        with self._lock:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_json(self.path, {"invocations": [*self.earlier(), entry]})

    def start(self) -> None:
        """Write now and then every ``every`` seconds, from a daemon thread."""
        self.write()

        def beat() -> None:
            while not self._stop.wait(self.every):
                self.write()

        self._thread = threading.Thread(target=beat, name="neuroflock-wall", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the heartbeat and write the final figure."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.write(finished=True)

    def summary(self) -> str:
        """One sentence for the report: this invocation's wall time and the folder's."""
        now = time.perf_counter() - self.t0
        before = self.earlier()
        total = now + sum(float(e.get("seconds", 0.0)) for e in before)
        text = f"Wall time of this invocation {now / 60:.1f} min ({self.workers} workers)"
        if before:
            text += (
                f"; of all {len(before) + 1} invocations that wrote this folder "
                f"{total / 60:.1f} min (a resumed invocation counts only its own time)"
            )
        return text + "."
