"""Independent jobs side by side in spawned local processes, one XLA thread each.

On this project's 2-core machines a small network's training step or a CMPC label
gains little from XLA's second thread (1.55 ms against 1.45 ms per DNN step), so two
single-threaded processes do about 1.5 times the work of one two-threaded process
(docs/learning.md, 2e). :func:`run_jobs` runs picklable callables that way, each
process's output prefixed with its job's name so that a log stays readable.

This module imports no JAX: the XLA flags must be in a worker's environment before its
first JAX computation, and the pool sets them before it spawns the workers.
"""

from __future__ import annotations

import contextlib
import io
import logging
import multiprocessing
import os
import socket
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, TextIO

from neuroflock.core.errors import NeuroflockError

SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
"""XLA_FLAGS of a pool worker: one compute thread, so that W workers use W cores."""

MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 36)}
"""glibc settings of a pool worker: every allocation from the heap, freed memory kept.

glibc serves an allocation above its mmap threshold (32 MB at most) with new pages
from the kernel and returns them on free, so a DAgger round, which builds arrays of
hundreds of MB anew (the aggregate's train and validation copies, their normalised
versions, the device copy), paid the kernel's page faults for all of them, more as the
aggregate grew. The obstacle DNN's rounds 42-44 took 29.1 s (median) against 15 s at round 3,
with these settings 14.7 s (``benchmarks/dagger_round_cost.py``, docs/learning.md 2e).
A worker keeps its peak heap until it exits, which a training process can afford.
glibc reads them at process start; other C libraries ignore them. The same variables
help ``neuroflock train`` run by hand."""


def worker_init(parent: int) -> None:
    """Local worker set-up: exit as soon as the coordinating process is gone.

    A SIGKILLed coordinator leaves its pool's workers blocked on (or still working
    through) its task queue; without this they would outlive it and keep writing.
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="neuroflock-parent-watch", daemon=True).start()


class _Prefixed(io.TextIOBase):
    """A text stream that starts every line (and every carriage-return redraw of a
    progress bar) with ``prefix``."""

    def __init__(self, stream: TextIO, prefix: str) -> None:
        self.stream = stream
        self.prefix = prefix
        self.at_start = True

    def write(self, s: str) -> int:
        out = []
        for ch in s:
            if self.at_start and ch not in "\r\n":
                out.append(self.prefix)
                self.at_start = False
            out.append(ch)
            if ch in "\r\n":
                self.at_start = True
        self.stream.write("".join(out))
        return len(s)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return False


def _run_named(name: str, fn: Callable[[], Any]) -> Any:
    """``fn()`` in a worker, its stdout and stderr lines prefixed ``[name]``."""
    out, err = sys.stdout, sys.stderr
    sys.stdout = _Prefixed(out, f"[{name}] ")  # type: ignore[assignment]
    sys.stderr = _Prefixed(err, f"[{name}] ")  # type: ignore[assignment]
    try:
        return fn()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        sys.stdout, sys.stderr = out, err


@contextlib.contextmanager
def _environment(**values: str) -> Iterator[None]:
    """``os.environ`` with ``values`` set for the block (spawned children inherit it)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_jobs(
    jobs: Sequence[tuple[str, Callable[[], Any]]],
    workers: int,
    on_done: Callable[[str, Any], None] | None = None,
) -> list[Any]:
    """Run ``(name, fn)`` jobs, ``workers`` at a time; their results in job order.

    ``fn`` must pickle (a module-level function or a ``functools.partial`` of one).
    ``workers`` 1 runs them here, one after another, with this process's threads;
    more spawn that many processes with one XLA thread each (and :data:`MALLOC_ENV`),
    started in job order (put the longest first). ``on_done(name, result)`` is called
    here as each job ends. A job's exception is raised once the jobs already running
    have ended (each of them keeps what it finished: the stages resume); jobs not
    started are dropped.
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    results: dict[int, Any] = {}
    if workers == 1 or len(jobs) <= 1:
        for i, (name, fn) in enumerate(jobs):
            results[i] = fn()
            if on_done is not None:
                on_done(name, results[i])
        return [results[i] for i in range(len(jobs))]
    ctx = multiprocessing.get_context("spawn")  # fork would copy JAX's threads
    failure: BaseException | None = None
    with (
        _environment(XLA_FLAGS=SINGLE_THREAD_XLA, **MALLOC_ENV),
        ProcessPoolExecutor(
            max_workers=min(workers, len(jobs)),
            mp_context=ctx,
            initializer=worker_init,
            initargs=(os.getpid(),),
        ) as pool,
    ):
        futures = {pool.submit(_run_named, name, fn): i for i, (name, fn) in enumerate(jobs)}
        try:
            while futures:
                finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                for f in finished:
                    i = futures.pop(f)
                    if f.cancelled():
                        continue
                    exc = f.exception()
                    if exc is not None:
                        if failure is None:
                            failure = exc
                            for g in futures:
                                g.cancel()
                        continue
                    results[i] = f.result()
                    if on_done is not None:
                        on_done(jobs[i][0], results[i])
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    if failure is not None:
        raise failure
    return [results[i] for i in range(len(jobs))]


def import_ray() -> Any:
    """Ray, or a one-line NeuroflockError saying how to install it."""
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


RAY_PROBE_SECONDS = 5.0
"""How long the address check waits for a TCP connection, then for a gRPC reply."""
RAY_INIT_SECONDS = 25.0
"""How long ``ray.init`` may take at an address that passed the check (its own retries
run far longer: a minute of log lines, or forever, whatever its settings)."""
RAY_HINT = "check the address and port: `ray status` on the head node prints them (default 6379)"
# The client preface of HTTP/2 (RFC 9113, 3.4) and an empty SETTINGS frame: a gRPC
# server, as Ray's GCS and its client server are, answers with a SETTINGS frame (type 4).
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def _host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``HOST:PORT`` or ``ray://HOST:PORT``; None for other forms."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        return None
    return host.strip("[]"), int(port)


def check_ray_address(address: str, seconds: float = RAY_PROBE_SECONDS) -> None:
    """NeuroflockError unless ``HOST:PORT`` (or ``ray://HOST:PORT``) is a gRPC server.

    Ray's client retries an address that nothing answers for minutes (``generate``
    once waited forever) and prints its warnings meanwhile; a listener that is not
    Ray takes the TCP connection and never replies. Both are told apart here in at most
    ``2 * seconds``: a refused or silent TCP connect, then no HTTP/2 SETTINGS frame in
    reply to the client preface. Other forms (``auto``) are left to Ray.
    """
    hp = _host_port(address)
    if hp is None:
        return
    where = f"Ray at {address!r}"
    try:
        conn = socket.create_connection(hp, timeout=seconds)
    except OSError as exc:
        why = exc.strerror or str(exc) or type(exc).__name__
        raise NeuroflockError(f"cannot reach {where}: {why}; {RAY_HINT}") from None
    try:
        conn.settimeout(seconds)
        conn.sendall(_H2_PREFACE)
        head = conn.recv(9)
    except OSError:
        head = b""
    finally:
        conn.close()
    if len(head) < 4 or head[3] != 4:
        raise NeuroflockError(
            f"cannot reach {where}: something answers there but not as a Ray head node "
            f"(no gRPC reply within {seconds:g} s); {RAY_HINT}"
        )


def _init(ray: Any, kwargs: dict[str, Any], level: int) -> None:
    with warnings.catch_warnings():
        # Ray starts its daemons by fork + exec, which JAX warns about needlessly.
        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
        ray.init(**kwargs, logging_level=level, log_to_driver=False)


def _init_within(ray: Any, kwargs: dict[str, Any], seconds: float) -> None:
    """``ray.init(**kwargs)`` in a daemon thread; TimeoutError after ``seconds``.

    Ray's warnings are kept out of the terminal (the one about the SIGTERM handler,
    which only the main thread may set, among them: a driver of a remote cluster
    needs none, the cluster cleans up after a driver that is gone).
    """
    failure: list[BaseException] = []

    def target() -> None:
        try:
            _init(ray, kwargs, logging.ERROR)
        except BaseException as exc:  # handed to the caller's thread
            failure.append(exc)

    thread = threading.Thread(target=target, name="neuroflock-ray-init", daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        raise TimeoutError(f"no connection within {seconds:g} s")
    if failure:
        raise failure[0]


def init_ray(ray: Any, address: str, cpus: int, seconds: float = RAY_INIT_SECONDS) -> None:
    """``ray.init`` for ``address`` (``local``: a new one-machine instance of ``cpus``
    CPUs, never the last cluster recorded on this host); a failure is one
    NeuroflockError line, within ``seconds`` plus the address check's time.

    The one way every ``--ray`` command reaches Ray: a remote address is checked first
    (:func:`check_ray_address`), so a typo costs seconds and no Ray log lines.
    """
    if address != "local":
        check_ray_address(address)  # its own one-line errors
    try:
        if address == "local":
            # Without an address ray.init joins the last cluster `ray start` (or a test)
            # left on this host, whose token this process may not hold. In the main
            # thread: the local instance's daemons are stopped by its SIGTERM handler.
            local = {"address": "local", "num_cpus": cpus, "include_dashboard": False}
            _init(ray, local, logging.WARNING)
        else:
            _init_within(ray, {"address": address}, seconds)
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        hint = "" if address == "local" else f"; {RAY_HINT}"
        raise NeuroflockError(f"cannot start or reach Ray at {address!r}: {first}{hint}") from None
