"""Block size of the strip kNN's first level (``neuroflock.core.neighbors``).

Usage: python benchmarks/knn_chunks.py [--agents 10000] [--k 24 13] [--chunks 64 128 256 512]
    [--dim 2] [--repeats 7] [--threads 1]

Times ``knn(pos, k)`` of one flock, uniform in a square (cube) at SPEC's initial
density, with the first level's block forced to each size in ``--chunks``, the
programs compiled ahead of time and called in turn (round robin, so a change in the
machine's load falls on all of them alike). Prints the median and minimum wall time
per call and checks that every block size gives the same indices. The library's own
choice (``_chunk``) is printed beside.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time


def run(agents: int, ks: list[int], chunks: list[int], dim: int, repeats: int) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from neuroflock.core import neighbors as nb

    rng = np.random.default_rng(0)
    side = 30.0 * (agents / 30) ** (1 / dim)
    pos = jnp.asarray(rng.uniform(-side / 2, side / 2, (1, agents, dim)).astype(np.float32))
    own = nb._chunk
    fns, ref = {}, {}
    try:
        for k in ks:
            for ch in chunks:
                nb._chunk = lambda plan, k, ch=ch: ch
                fn = jax.jit(lambda p, k=k: nb.knn(p, k)).lower(pos).compile()
                out = np.asarray(fn(pos))
                if k in ref and not (ref[k] == out).all():
                    raise SystemExit(f"block {ch} changed the indices at k = {k}")
                ref.setdefault(k, out)
                fns[(k, ch)] = fn
    finally:
        nb._chunk = own
    times: dict[tuple[int, int], list[float]] = {key: [] for key in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(pos))
            times[key].append(time.perf_counter() - t0)
    print(f"jax {jax.__version__}, {agents} agents in {dim}D, {repeats} calls each")
    for (k, ch), ts in times.items():
        plan = nb._plan(agents, dim, k)
        h, w = plan.levels[0]
        cands = (2 * h + 1) ** (dim - 1) * 2 * w
        mark = " (the library's)" if ch == own(plan, k) else ""
        print(
            f"k {k:3d} ({cands} candidates), block {ch:5d}{mark}: median "
            f"{1e3 * statistics.median(ts):8.2f} ms, min {1e3 * min(ts):8.2f} ms",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=10_000)
    ap.add_argument("--k", type=int, nargs="+", default=[24, 13])
    ap.add_argument("--chunks", type=int, nargs="+", default=[64, 128, 256, 512])
    ap.add_argument("--dim", type=int, default=2, choices=[2, 3])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="pin XLA to N threads (0: all)")
    args = ap.parse_args()
    if args.threads and "NEUROFLOCK_BENCH_PINNED" not in os.environ:
        env = dict(os.environ, NEUROFLOCK_BENCH_PINNED="1")
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false "
            f"intra_op_parallelism_threads={args.threads}"
        ).strip()
        os.execve(sys.executable, [sys.executable, *sys.argv], env)
    run(args.agents, args.k, args.chunks, args.dim, args.repeats)


if __name__ == "__main__":
    main()
