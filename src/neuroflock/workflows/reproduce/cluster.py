"""``reproduce --ray ADDRESS|local``: the stages of a reproduction as Ray tasks.

:class:`RayExecutor` is the stage runner's (:class:`~neuroflock.workflows.reproduce.stages.
Stages`) other way to run its jobs: every stage that the runner would hand to a local
process becomes a Ray task that declares one CPU and the stage's estimated memory
(:mod:`neuroflock.workflows.reproduce.plan`), with one XLA thread and the pool's glibc settings in
its environment (:data:`~neuroflock.workflows.pool.SINGLE_THREAD_XLA`,
:data:`~neuroflock.workflows.pool.MALLOC_ENV`). The driver keeps what it does locally:
it decides what is done (``stage.json``, :func:`~neuroflock.workflows.reproduce.stages.
stage_done`) and skips it without a task, and it submits the stages in the runner's
order (data, the models, the untimed evaluations at once, then the timed ones, the size
sweep and robustness one at a time). A data stage runs in the driver and spreads its
chunks as Ray tasks (:func:`~neuroflock.workflows.dataset.generate`'s ``ray_address``).

Faults: a task whose worker or node dies is retried (``max_retries``, :data:`RETRIES`)
on another node; its stage runs :func:`~neuroflock.workflows.reproduce.stages.run_stage` again
on the same folder, so a model resumes from its epoch checkpoint and kept DAgger rounds,
a data stage from its finished chunks. A stage's own exception is not retried (it would
fail again); the driver raises it once the other submitted stages have ended. Killing
the driver ends its tasks (Ray's job ownership); rerunning the same command skips the
finished stages and resumes the rest.

Every task reads and writes the report folder by its path, so that folder must be on a
file system that every node mounts at the same path (NFS, a cluster file system).
:meth:`RayExecutor.start` checks that: one probe task per node reads a file the driver
wrote and writes one the driver reads; a node that cannot is one clear error before any
work. Ray's authentication is left at its default (token authentication in Ray 2.61).
Ray is imported only here, and only when an executor starts.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from neuroflock.core.errors import NeuroflockError
from neuroflock.workflows.pool import (
    MALLOC_ENV,
    SINGLE_THREAD_XLA,
    _run_named,
    import_ray,
    init_ray,
)

if TYPE_CHECKING:
    from neuroflock.workflows.reproduce.stages import StageJob

RETRIES = 3
"""Times a stage's task is run again after its worker or node died."""
PROBE_SECONDS = 120.0
"""How long the shared-disk probe waits for every node."""
PROBE_DIR = ".ray-probe"
"""Folder of the shared-disk probe's files, inside the report folder (removed after)."""
TASK_ENV = {"XLA_FLAGS": SINGLE_THREAD_XLA, **MALLOC_ENV}
"""A stage task's environment: one XLA thread for its one CPU, the pool's glibc settings."""


def _stage_task(job: StageJob) -> tuple[bool, float]:
    """A stage in a Ray worker: (whether it ran, its seconds), output lines prefixed."""
    return _run_named(job.name, job)


def _probe_task(folder: str, token: str) -> tuple[str, bool]:
    """In a node: (its host name, whether it sees the driver's probe file); it writes
    its own file for the driver to find."""
    seen = (Path(folder) / f"driver-{token}").is_file()
    # A node that cannot write: the driver finds no file from it and says so.
    with contextlib.suppress(OSError):
        (Path(folder) / f"node-{token}-{os.getpid()}-{socket.gethostname()}").write_text("ok")
    return socket.gethostname(), seen


class RayExecutor:
    """Run stage jobs as Ray tasks on the cluster at ``address``.

    Args:
      address: ``local`` (a cluster of this machine's CPUs, or ``cpus`` of them, started
        by :meth:`start` and stopped by :meth:`close`) or an address for
        ``ray.init(address=...)`` (``auto``, ``HOST:PORT``, ``ray://HOST:10001``).
      root: the report folder, which every node must see at the same path.
      memory: peak bytes per stage name (``models/basic-dnn``), declared as each task's
        ``memory`` resource (capped at the largest node's); a stage without: none.
      retries: :data:`RETRIES`.
      cpus: CPUs of a ``local`` cluster (default: this machine's).
      say: where the executor's lines go (stderr by default).
    """

    def __init__(
        self,
        address: str,
        root: Path,
        *,
        memory: dict[str, int] | None = None,
        retries: int = RETRIES,
        cpus: int | None = None,
        say: Callable[[str], None] | None = None,
    ) -> None:
        if not address:
            raise NeuroflockError("--ray takes 'local' or a cluster address, got ''")
        self.address = address
        self.root = Path(root).absolute()
        self.memory = dict(memory or {})
        self.retries = retries
        self.cpus = cpus
        self.say = say or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._ray: Any = None
        self._started = False
        self._node_memory = 0.0

    # ------------------------------------------------------------------ connection

    def start(self) -> RayExecutor:
        """Connect to (or start) the cluster and check the shared disk; returns self."""
        ray = import_ray()
        self._ray = ray
        if not ray.is_initialized():
            init_ray(ray, self.address, self.cpus or os.cpu_count() or 1)
            self._started = True
        try:
            nodes = self._nodes()
            if not nodes:
                raise NeuroflockError(f"the Ray cluster at {self.address!r} has no node with CPUs")
            self._node_memory = max(float(n["Resources"].get("memory", 0.0)) for n in nodes)
            cpus = sum(float(n["Resources"].get("CPU", 0.0)) for n in nodes)
            self.say(f"ray: {len(nodes)} node(s) with CPUs, {cpus:g} CPUs, at {self.address}")
            self.check_shared_disk(nodes)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Disconnect (and stop a ``local`` cluster this executor started)."""
        if self._started and self._ray is not None and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False

    def __enter__(self) -> RayExecutor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _nodes(self) -> list[dict[str, Any]]:
        """The alive nodes that can run a stage (some CPUs)."""
        return [
            n
            for n in self._ray.nodes()
            if n.get("Alive") and float(n.get("Resources", {}).get("CPU", 0.0)) > 0
        ]

    def check_shared_disk(self, nodes: Sequence[dict[str, Any]] | None = None) -> None:
        """NeuroflockError unless every node with CPUs sees the report folder: a probe
        task pinned to each reads the driver's file and writes its own."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        ray = self._ray
        nodes = list(nodes if nodes is not None else self._nodes())
        probe = self.root / PROBE_DIR
        probe.mkdir(parents=True, exist_ok=True)
        token = uuid.uuid4().hex
        (probe / f"driver-{token}").write_text("ok")
        task = ray.remote(num_cpus=0, max_retries=0)(_probe_task)
        refs = [
            task.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            ).remote(str(probe), token)
            for n in nodes
        ]
        try:
            try:
                answers = ray.get(refs, timeout=PROBE_SECONDS)
            except ray.exceptions.GetTimeoutError:
                raise NeuroflockError(
                    f"Ray: the shared-disk probe got no answer from every node in "
                    f"{PROBE_SECONDS:.0f} s (busy or unreachable nodes)"
                ) from None
            written = {p.name.split("-", 3)[-1] for p in probe.glob(f"node-{token}-*")}
            for node, (host, seen) in zip(nodes, answers, strict=True):
                if not seen or host not in written:
                    what = "cannot see the driver's files" if not seen else "wrote a file"
                    what += "" if not seen else " the driver cannot see"
                    raise NeuroflockError(
                        f"{self.root} is not on a disk every Ray node shares: node {host} "
                        f"({node.get('NodeManagerAddress', '?')}) {what}; put --out on a "
                        "shared file system mounted at the same path on every node"
                    )
        finally:
            for p in probe.glob(f"*-{token}*"):
                p.unlink(missing_ok=True)
            with contextlib.suppress(OSError):  # another driver's probe is still there
                probe.rmdir()

    # ------------------------------------------------------------------ stages

    def options(self, job: StageJob) -> dict[str, Any]:
        """A stage task's Ray options: one CPU, its memory, retries, environment."""
        opts: dict[str, Any] = {
            "num_cpus": 1,
            "max_retries": self.retries,
            # An exception of the stage itself is not retried: it would fail again.
            "retry_exceptions": False,
            "runtime_env": {"env_vars": dict(TASK_ENV)},
        }
        memory = self.memory.get(job.name, 0)
        if memory > 0:
            # A request above every node's memory would wait for ever: cap it.
            cap = int(self._node_memory) if self._node_memory else memory
            opts["memory"] = min(int(memory), cap)
        return opts

    def run(
        self,
        jobs: Sequence[StageJob],
        on_done: Callable[[str, tuple[bool, float]], None] | None = None,
        *,
        one_at_a_time: bool = False,
    ) -> list[tuple[bool, float]]:
        """Run ``jobs`` as tasks, all at once (Ray places them as CPUs and memory free
        up) or ``one_at_a_time``; their ``(ran, seconds)`` in job order.

        ``on_done(name, result)`` is called here as each ends. A stage's exception (or a
        task lost more than ``retries`` times) is raised once every other submitted
        stage has ended, so that their work is kept."""
        if self._ray is None:
            raise RuntimeError("RayExecutor.run before start()")
        ray = self._ray
        task = ray.remote(_stage_task)
        results: dict[int, tuple[bool, float]] = {}
        failure: BaseException | None = None
        queue = list(enumerate(jobs))
        running: dict[Any, int] = {}
        while queue or running:
            while queue and (not one_at_a_time or not running):
                i, job = queue.pop(0)
                running[task.options(**self.options(job)).remote(job)] = i
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                i = running.pop(ref)
                try:
                    results[i] = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    # The stage's own exception (RayTaskError subclasses its class).
                    failure = failure or exc
                    continue
                except ray.exceptions.RayError as exc:
                    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                    failure = failure or NeuroflockError(
                        f"stage {jobs[i].name} lost its Ray worker {self.retries + 1} times: "
                        f"{first}"
                    )
                    continue
                if on_done is not None:
                    on_done(jobs[i].name, results[i])
            if failure is not None:
                queue.clear()  # not started: dropped, as the local pool does
        if failure is not None:
            raise failure
        return [results[i] for i in range(len(jobs))]

    def run_one(self, job: StageJob) -> tuple[bool, float]:
        """One stage as a task, waited for: (whether it ran, its seconds)."""
        return self.run([job])[0]
