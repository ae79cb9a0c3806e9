"""One control step of the DNC and of Reynolds against flock size (issue #18: large flocks).

Usage: python benchmarks/sizes.py [--sizes 1000 10000 100000] [--repeats 7] [--threads 1]
       [--model basic-dnn] [--memory 1000 10000 100000]

For each size n (one flock of the ``basic`` scenario, seeded initial state, the
initial box growing with sqrt(n)) it prints the median (and minimum) wall time of

- ``knn``: the 5 nearest neighbours of every agent (``neuroflock.spatial.neighbors.knn``),
- ``reynolds``: Reynolds' control step (kNN + rules),
- ``dnc``: the DNC's control step (kNN, features, the network): the model at
  ``--model`` (a folder or a shipped name; default the shipped basic DNN) when it
  exists, else an untrained network of the paper's shape (5 x 64,
  sigmoid; speed does not depend on the weights),
- ``metrics``: :func:`neuroflock.spatial.metrics.compute_metrics` of a 2-state
  trajectory, per state (NumPy/SciPy, after the run, not in the control loop),

each over ``--repeats`` calls after one warm-up call (compile excluded, results
waited for with ``block_until_ready``), with the control steps per second they allow,
and the median CPU time of the process per call (steadier on a loaded machine).
Then the peak resident memory (``VmHWM``, reset after the imports) of a fresh process
per ``--memory`` size that builds the state and runs one step of each controller,
beside the memory of such a process before it builds anything.

XLA uses every core unless ``--threads N`` pins it: the flag is read when JAX starts,
so the script re-executes itself with ``XLA_FLAGS`` set before importing JAX.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from _pin import pin_threads


def _timings(fn: Any, args: tuple, repeats: int) -> tuple[float, float, float]:
    """Median and least wall seconds, and median CPU seconds (this process, all its
    threads), of ``fn(*args)`` over ``repeats`` calls after a warm-up (the compile).

    On a loaded machine the CPU time is the steadier figure: it leaves out the time
    other processes hold the cores."""
    import jax

    jax.block_until_ready(fn(*args))  # compile
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), min(wall), statistics.median(cpu)


def controllers(agents: int, model: str) -> tuple[Any, dict[str, tuple[Any, Any, Any]]]:
    """The seeded initial state of ``agents`` agents and ``{name: (ctrl, params, carry)}``."""
    import numpy as np

    from neuroflock.controllers import make_controller
    from neuroflock.controllers.dnc import make_dnc
    from neuroflock.core.config import RunConfig, ScenarioConfig
    from neuroflock.learning import models
    from neuroflock.learning.features import feature_size
    from neuroflock.learning.modelio import Normalizer, TrainedModel, load_model, resolve_model
    from neuroflock.scenarios import get_scenario, initial_state

    cfg = RunConfig(scenario=ScenarioConfig(agents=agents))
    scen = get_scenario("basic")
    state = initial_state(cfg)
    reynolds, rparams = make_controller(cfg, scen)
    if model and resolve_model(model).is_dir():
        trained = load_model(model)
    else:
        f = feature_size(scen)
        spec = models.paper_spec("dnn", f, 2)  # 5 x 64 sigmoid
        meta = {
            "features": {"encoding": "relative", "neighbors": 5, "size": f},
            "scenario": {"name": "basic", "dim": 2},
            "plant": {"amax": cfg.plant.amax},
        }
        ones = Normalizer(np.zeros(f, np.float32), np.ones(f, np.float32), 1e-3)
        out = Normalizer(np.zeros(2, np.float32), np.ones(2, np.float32), 1e-3)
        trained = TrainedModel(spec, models.to_tensors(models.init_params(spec)), ones, out, meta)
    dnc, dparams = make_dnc(trained, scen, cfg.plant.amax)
    return state, {
        "reynolds": (reynolds, rparams, reynolds.init(rparams, state)),
        "dnc": (dnc, dparams, dnc.init(dparams, state)),
    }


def run(sizes: list[int], repeats: int, model: str, threads: int) -> None:
    """Print one line per (size, case)."""
    import jax
    import numpy as np

    from neuroflock.spatial.metrics import MetricSettings, compute_metrics
    from neuroflock.spatial.neighbors import knn

    pinned = f"XLA pinned to {threads} thread(s)" if threads else "XLA on all cores"
    from neuroflock.learning.modelio import resolve_model

    what = model if model and resolve_model(model).is_dir() else "untrained 5 x 64 sigmoid DNN"
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, {pinned}; dnc: {what}", flush=True)
    nearest = jax.jit(knn, static_argnums=1)
    for n in sizes:
        state, ctrls = controllers(n, model)
        cases: list[tuple[str, Any, tuple]] = [("knn", nearest, (state.pos, 5))]
        for name, (ctrl, params, carry) in ctrls.items():
            cases.append((name, jax.jit(ctrl.step), (params, state, carry)))
        for name, fn, args in cases:
            sec, best, cpu = _timings(fn, args, repeats)
            print(
                f"{name:8s} {n:7d} agents: median {1e3 * sec:9.2f} ms (min {1e3 * best:8.2f},"
                f" cpu {1e3 * cpu:8.2f}), {1 / sec:8.1f} steps/s, {repeats} calls",
                flush=True,
            )
        pos = np.asarray(state.pos, np.float64)[:, None].repeat(2, axis=1)  # (1, 2, n, 2)
        pos[:, 1] += 0.5
        t0 = time.perf_counter()
        compute_metrics(
            pos, np.zeros_like(pos), settings=MetricSettings(dmin=2.0, r=6.0, curve_stride=1)
        )
        sec = (time.perf_counter() - t0) / 2
        print(f"metrics  {n:7d} agents: {1e3 * sec:9.2f} ms per state (all metrics)", flush=True)


def _rss_mib(field: str) -> float:
    """``VmRSS`` (now) or ``VmHWM`` (peak) of this process in MiB, from /proc."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def peak_memory(n: int, model: str) -> None:
    """In this (fresh) process: the resident memory after imports, then the peak while
    building the state of ``n`` agents and running one step of each controller."""
    import jax

    import neuroflock.controllers  # noqa: F401  (the package's import cost)

    jax.block_until_ready(jax.numpy.zeros(1))  # start the CPU client too
    base = _rss_mib("VmRSS")
    # Linux: reset the peak to the current size, so that the peak below is this work's.
    with contextlib.suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")
    state, ctrls = controllers(n, model)
    for ctrl, params, carry in ctrls.values():
        jax.block_until_ready(jax.jit(ctrl.step)(params, state, carry))
    peak = _rss_mib("VmHWM")
    print(
        f"memory   {n:7d} agents: peak RSS {peak:8.1f} MiB building the state and a step of"
        f" each controller (compile included), {peak - base:7.1f} MiB above the"
        f" {base:.1f} MiB after imports",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000, 10_000, 100_000])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=0, help="pin XLA to N threads (0: all)")
    ap.add_argument("--model", default="basic-dnn", help="model folder or shipped name")
    ap.add_argument("--memory", type=int, nargs="*", default=[1000, 10_000, 100_000])
    ap.add_argument("--memory-child", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    pin_threads(args.threads)
    if args.memory_child:
        peak_memory(args.memory_child, args.model)
        return
    run(args.sizes, args.repeats, args.model, args.threads)
    for n in args.memory:
        # A fresh process per size: ru_maxrss only ever grows within one.
        cmd = [sys.executable, __file__, "--memory-child", str(n), "--model", args.model]
        subprocess.run([*cmd, "--threads", str(args.threads)], check=True)


if __name__ == "__main__":
    main()
