"""Wall time and samples per second of generating a CMPC training set.

Usage: python benchmarks/generate.py [--scenario basic] [--runs 100] [--agents 30]
       [--time 100] [--chunk-runs 10] [--workers 1] [--ray ADDRESS] [--seed 1]
       [--set cmpc.iterations=50 ...] [--out DIR] [--keep]

Generates into a fresh temporary store (or ``--out``, which must not exist) with the
current CMPC defaults and prints the wall time including compilation and process
start-up, and the samples (runs x control steps x agents) per second. The JAX
persistent compilation cache is used as by the CLI (``NEUROFLOCK_JAX_CACHE``), so a
second run measures without most compile time.

Thread settings: XLA's CPU client uses every core of the machine for one jitted
call (2 here); with ``--workers N`` each of the N processes does, so they share the
cores. Nothing is pinned.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="basic")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--time", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--chunk-runs", type=int, default=10)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--ray", default=None, help="Ray address or 'local'")
    ap.add_argument("--encoding", default="relative")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None, help="store folder (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary store")
    args = ap.parse_args()

    import jax

    from neuroflock.commands.common import enable_compilation_cache
    from neuroflock.core.config import RunConfig, ScenarioConfig, override
    from neuroflock.workflows.dataset.generation import generate
    from neuroflock.workflows.dataset.reader import open_dataset

    enable_compilation_cache()
    cfg = RunConfig(
        scenario=ScenarioConfig(name=args.scenario, agents=args.agents),
        controller="cmpc",
        runs=args.runs,
        time=args.time,
        seed=args.seed,
    )
    cfg = override(cfg, dict(item.split("=", 1) for item in args.set))
    tmp = None
    if args.out is None:
        tmp = Path(tempfile.mkdtemp(prefix="nf-generate-"))
        out = tmp / "data"
    else:
        out = Path(args.out)
        if out.exists():
            raise SystemExit(f"{out} exists: the benchmark measures a fresh store")
    print(
        f"jax {jax.__version__}, {os.cpu_count()} CPUs, {args.scenario}: {args.runs} runs x "
        f"{cfg.control_steps} control steps x {args.agents} agents, chunk {args.chunk_runs} "
        f"runs, workers {args.workers}, ray {args.ray}, cmpc T={cfg.cmpc.horizon} "
        f"iterations={cfg.cmpc.iterations} rule={cfg.cmpc.rule}"
    )
    try:
        t0 = time.perf_counter()
        generate(
            cfg,
            out,
            chunk_runs=args.chunk_runs,
            workers=args.workers,
            ray_address=args.ray,
            encoding=args.encoding,
        )
        wall = time.perf_counter() - t0
        info = open_dataset(out).info()
        samples = info["counts"]["samples"]
        steps = args.runs * cfg.control_steps
        print(
            f"wall {wall:.1f} s, {samples:,} samples, {samples / wall:,.0f} samples/s, "
            f"{1e3 * wall / steps:.3f} ms per flock-control-step"
        )
        lab = info["labels"]
        print(f"labels sd {lab['sd']}, at amax bound {100 * lab['at_bound_fraction']:.2f}%")
    finally:
        if tmp is not None and not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
