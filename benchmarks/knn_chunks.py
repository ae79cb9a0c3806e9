"""Block sizes of the strip kNN (``neuroflock.core.neighbors``): the first level's
blocks and the passes that redo the agents it could not vouch for.

Usage: python benchmarks/knn_chunks.py [--agents 10000] [--k 24 13] [--chunks 64 128 256 512]
    [--fix-fractions 64 400] [--dim 2] [--state uniform|clustered] [--repeats 7] [--threads 1]

Times ``knn(pos, k)`` of one flock, uniform in a square (cube) at SPEC's initial
density (``--state clustered``: 50 tight clusters in the same square, which many agents
fail the first level in), with the first level's block forced to each size in
``--chunks`` and, with ``--fix-fractions``, the library's block and each redo fraction
(``FIX_FRACTION``: passes of ``max(128, n // F)`` agents) instead; the programs
compiled ahead of time and called in turn (round robin, so a change in the machine's
load falls on all of them alike). Prints the median and minimum wall time per call and
checks that every variant gives the same indices. The library's own choices are marked.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _pin import pin_threads


def run(
    agents: int,
    ks: list[int],
    chunks: list[int],
    fractions: list[int],
    dim: int,
    state: str,
    repeats: int,
) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from neuroflock.core import neighbors as nb

    rng = np.random.default_rng(0)
    side = 30.0 * (agents / 30) ** (1 / dim)
    if state == "clustered":
        centres = rng.uniform(-side / 2, side / 2, (50, dim))
        pts = centres[rng.integers(0, 50, agents)] + rng.normal(0, side / 60, (agents, dim))
    else:
        pts = rng.uniform(-side / 2, side / 2, (agents, dim))
    pos = jnp.asarray(pts[None].astype(np.float32))
    own, own_fraction = nb._chunk, nb.FIX_FRACTION
    # (label, block or None for the library's, redo fraction)
    variants = [(f"block {ch:5d}", ch, own_fraction) for ch in chunks]
    variants += [(f"redo n/{f:<5d}", None, f) for f in fractions]
    fns, ref = {}, {}
    try:
        for k in ks:
            for label, ch, fraction in variants:
                nb._chunk = own if ch is None else (lambda plan, k, ch=ch: ch)
                nb.FIX_FRACTION = fraction
                fn = jax.jit(lambda p, k=k: nb.knn(p, k)).lower(pos).compile()
                out = np.asarray(fn(pos))
                if k in ref and not (ref[k] == out).all():
                    raise SystemExit(f"{label} changed the indices at k = {k}")
                ref.setdefault(k, out)
                fns[(k, label, ch, fraction)] = fn
    finally:
        nb._chunk, nb.FIX_FRACTION = own, own_fraction
    times: dict[tuple, list[float]] = {key: [] for key in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(pos))
            times[key].append(time.perf_counter() - t0)
    print(f"jax {jax.__version__}, {agents} agents in {dim}D ({state}), {repeats} calls each")
    for (k, label, ch, fraction), ts in times.items():
        plan = nb._plan(agents, dim, k)
        h, w = plan.levels[0]
        cands = (2 * h + 1) ** (dim - 1) * 2 * w
        ours = (ch is None or ch == own(plan, k)) and fraction == own_fraction
        mark = " (the library's)" if ours else ""
        print(
            f"k {k:3d} ({cands} candidates), {label}{mark}: median "
            f"{1e3 * statistics.median(ts):8.2f} ms, min {1e3 * min(ts):8.2f} ms",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=10_000)
    ap.add_argument("--k", type=int, nargs="+", default=[24, 13])
    ap.add_argument("--chunks", type=int, nargs="*", default=[64, 128, 256, 512])
    ap.add_argument("--fix-fractions", type=int, nargs="*", default=[], help="redo fractions")
    ap.add_argument("--dim", type=int, default=2, choices=[2, 3])
    ap.add_argument("--state", default="uniform", choices=["uniform", "clustered"])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="pin XLA to N threads (0: all)")
    args = ap.parse_args()
    pin_threads(args.threads)
    run(args.agents, args.k, args.chunks, args.fix_fractions, args.dim, args.state, args.repeats)


if __name__ == "__main__":
    main()
