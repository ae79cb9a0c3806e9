"""Median milliseconds per control step of CMPC and DMPC (n = 30, T = 6 by default).

Usage::

    python benchmarks/mpc.py [--agents 30] [--batch 100] [--repeats 30] [--scenario basic]
                             [--gradient analytic,autodiff] [--set cmpc.iterations=50 ...]
                             [--xla-default]

For each controller and gradient it times one jitted control step (the solve, warm
started from the previous step's plan) on one flock and on ``--batch`` flocks, and
prints the median and minimum ms per step, ms per flock, the iterations run and the
final objective (mean over problems). Compile time is excluded (one warm-up call).

Thread settings: unless ``--xla-default`` is given, XLA runs on one thread
(``--xla_cpu_multi_thread_eigen=false``) without YNNPACK fusions
(``--xla_cpu_experimental_ynn_fusion_type=``), set before JAX starts. On this 2-core
machine that is fastest for this work: YNNPACK's reduction fusions cost about 8x on
the small (T, B, n, n) pair reductions, and a second thread collapses when the other
core is busy. ``intra_op_parallelism_threads`` is not an XLA flag and is not needed.
"""

from __future__ import annotations

import os
import sys

FLAGS = "--xla_cpu_multi_thread_eigen=false --xla_cpu_experimental_ynn_fusion_type="
if "--xla-default" not in sys.argv:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + FLAGS).strip()

import argparse  # noqa: E402  (after XLA_FLAGS: JAX reads them when it starts)
import statistics  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from neuroflock.core.config import RunConfig, override  # noqa: E402
from neuroflock.workflows.evaluate import time_control_step  # noqa: E402


def time_controller(cfg: RunConfig, batch: int, repeats: int) -> dict[str, float]:
    """Time ``cfg.controller``'s control step on ``batch`` flocks of ``cfg.scenario``."""
    times, carry = time_control_step(override(cfg, {"runs": batch}), batch, repeats)
    return {
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "iterations": float(carry.iterations),
        "cost": float(np.mean(np.asarray(carry.cost))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--scenario", default="basic")
    ap.add_argument("--controllers", default="cmpc,dmpc")
    ap.add_argument("--gradient", default="analytic", help="analytic, autodiff or both (a,b)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--xla-default", action="store_true", help="keep XLA's thread defaults")
    args = ap.parse_args()
    flags = os.environ.get("XLA_FLAGS", "")
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, XLA_FLAGS={flags!r}")
    print(f"scenario {args.scenario}, n = {args.agents}, overrides {args.set or 'none'}")
    head = (
        f"{'controller':10s} {'gradient':9s} {'T':>2s} {'flocks':>6s} {'ms/step':>9s} {'min':>8s}"
    )
    print(f"{head} {'ms/flock':>9s} {'iters':>5s} {'rule':>8s} {'cost':>11s}")
    overrides = dict(kv.split("=", 1) for kv in args.set)
    for name in args.controllers.split(","):
        for grad in args.gradient.split(","):
            cfg = override(
                RunConfig(),
                {
                    "scenario.name": args.scenario,
                    "scenario.agents": args.agents,
                    "controller": name,
                    f"{name}.gradient": grad,
                    **overrides,
                },
            )
            m = getattr(cfg, name)
            for b in (1, args.batch):
                r = time_controller(cfg, b, args.repeats)
                print(
                    f"{name:10s} {grad:9s} {m.horizon:2d} {b:6d} {r['median_ms']:9.3f} "
                    f"{r['min_ms']:8.3f} {r['median_ms'] / b:9.3f} {r['iterations']:5.0f} "
                    f"{m.rule:>8s} {r['cost']:11.5g}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
