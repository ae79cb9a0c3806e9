"""``--threads N`` of the benchmarks: pin XLA to N threads before JAX starts.

XLA reads its flags when its CPU client starts, so a script that was asked for N threads
re-executes itself once with ``XLA_FLAGS`` set (and a marker, so the child does not do
it again). Imported as ``from _pin import pin_threads`` by scripts run as
``python benchmarks/NAME.py`` (their folder is first on ``sys.path``).
"""

from __future__ import annotations

import os
import sys

PINNED = "NEUROFLOCK_BENCH_PINNED"
"""Set in the re-executed process: its flags are already in place."""


def pin_threads(threads: int) -> None:
    """Re-execute this script with XLA pinned to ``threads`` threads; 0, or in the child
    that already runs pinned: return and change nothing."""
    if not threads or PINNED in os.environ:
        return
    env = dict(os.environ, **{PINNED: "1"})
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false "
        f"intra_op_parallelism_threads={threads}"
    ).strip()
    os.execve(sys.executable, [sys.executable, *sys.argv], env)
