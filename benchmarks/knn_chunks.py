"""Block sizes of the strip kNN (``neuroflock.spatial.neighbors``): the first level's
blocks and the passes that redo the agents it could not vouch for.

Usage: python benchmarks/knn_chunks.py [--agents 10000] [--k 24 13] [--chunks 64 128 256 512]
    [--fix-fractions 64 400] [--windows 1.0 0.65] [--dim 2] [--state uniform|clustered]
    [--trajectories EVAL/CONTROLLER/trajectories.npz --run 0 --step 1002] [--repeats 7]
    [--threads 1]

Times ``knn(pos, k)`` of one flock, uniform in a square (cube) at SPEC's initial
density (``--state clustered``: 50 tight clusters in the same square, which many agents
fail the first level in), with the first level's block forced to each size in
``--chunks`` and, with ``--fix-fractions``, the library's block and each redo fraction
(``FIX_FRACTION``: passes of ``max(128, n // F)`` agents) instead, and with
``--windows`` each 2D first-level window (``WINDOW``: its half-width over ``k *
STRIP_HEIGHT``; 1.0 and no second level is the search before 2026-12-24, marked
"before"). ``--trajectories`` times a flown state instead: the positions of run
``--run`` at time step ``--step`` of an evaluation's ``trajectories.npz`` (its agents
and dimension). The programs are compiled ahead of time and called in turn (round
robin, so a change in the machine's load falls on all of them alike). Prints the
median and minimum wall time per call and checks that every variant gives the same
indices. The library's own choices are marked.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

from _pin import pin_threads


def run(
    agents: int,
    ks: list[int],
    chunks: list[int],
    fractions: list[int],
    windows: list[str],
    dim: int,
    state: str,
    repeats: int,
    trajectories: str | None = None,
    run_index: int = 0,
    step: int = -1,
) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from neuroflock.spatial import neighbors as nb

    rng = np.random.default_rng(0)
    side = 30.0 * (agents / 30) ** (1 / dim)
    if trajectories:
        with np.load(trajectories, allow_pickle=False) as z:
            pts = z["pos"][run_index, step]
        agents, dim = pts.shape
        state = f"{trajectories}, run {run_index}, step {step}"
    elif state == "clustered":
        centres = rng.uniform(-side / 2, side / 2, (50, dim))
        pts = centres[rng.integers(0, 50, agents)] + rng.normal(0, side / 60, (agents, dim))
    else:
        pts = rng.uniform(-side / 2, side / 2, (agents, dim))
    pos = jnp.asarray(pts[None].astype(np.float32))
    own, own_fraction, own_window, own_plan = nb._block_rows, nb.FIX_FRACTION, nb.WINDOW, nb._plan

    def before(n: int, d: int, k: int):
        """The 2D search before 2026-12-24: the full window, no second level."""
        p = own_plan(n, d, k)
        return p if d != 2 else dataclasses.replace(p, levels=(p.levels[0], p.levels[2]))

    # (label, block or None for the library's, redo fraction, window or None, plan)
    variants = [(f"block {ch:5d}", ch, own_fraction, None, own_plan) for ch in chunks]
    variants += [(f"redo n/{f:<5d}", None, f, None, own_plan) for f in fractions]
    for w in windows:
        if w == "before":
            variants.append(("before        ", None, own_fraction, 1.0, before))
        else:
            variants.append((f"window {float(w):<6g} ", None, own_fraction, float(w), own_plan))
    fns, ref, cands = {}, {}, {}
    try:
        for k in ks:
            for label, ch, fraction, window, plan_fn in variants:
                nb._block_rows = own if ch is None else (lambda plan, k, ch=ch: ch)
                nb.FIX_FRACTION = fraction
                nb.WINDOW = own_window if window is None else window
                nb._plan = plan_fn
                fn = jax.jit(lambda p, k=k: nb.knn(p, k)).lower(pos).compile()
                out = np.asarray(fn(pos))
                if k in ref and not (ref[k] == out).all():
                    raise SystemExit(f"{label} changed the indices at k = {k}")
                ref.setdefault(k, out)
                key = (k, label, ch, fraction, window)
                fns[key] = fn
                plan = plan_fn(agents, dim, k)
                ours = (ch is None or ch == own(plan, k)) and fraction == own_fraction
                ours = ours and window in (None, own_window) and plan_fn is own_plan
                h, w = plan.levels[0]
                cands[key] = ((2 * h + 1) ** (dim - 1) * 2 * w, ours)
    finally:
        nb._block_rows, nb.FIX_FRACTION = own, own_fraction
        nb.WINDOW, nb._plan = own_window, own_plan
    times: dict[tuple, list[float]] = {key: [] for key in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(pos))
            times[key].append(time.perf_counter() - t0)
    print(f"jax {jax.__version__}, {agents} agents in {dim}D ({state}), {repeats} calls each")
    for key, ts in times.items():
        k, label = key[:2]
        n_cands, ours = cands[key]
        mark = " (the library's)" if ours else ""
        print(
            f"k {k:3d} ({n_cands} candidates), {label}{mark}: median "
            f"{1e3 * statistics.median(ts):8.2f} ms, min {1e3 * min(ts):8.2f} ms",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=10_000)
    ap.add_argument("--k", type=int, nargs="+", default=[24, 13])
    ap.add_argument("--chunks", type=int, nargs="*", default=[64, 128, 256, 512])
    ap.add_argument("--fix-fractions", type=int, nargs="*", default=[], help="redo fractions")
    ap.add_argument(
        "--windows", nargs="*", default=[], help="2D first-level windows (WINDOW), or 'before'"
    )
    ap.add_argument("--trajectories", help="an evaluation's trajectories.npz: time its state")
    ap.add_argument("--run", type=int, default=0, help="run of --trajectories")
    ap.add_argument("--step", type=int, default=-1, help="time step of --trajectories")
    ap.add_argument("--dim", type=int, default=2, choices=[2, 3])
    ap.add_argument("--state", default="uniform", choices=["uniform", "clustered"])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="pin XLA to N threads (0: all)")
    args = ap.parse_args()
    pin_threads(args.threads)
    for w in args.windows:
        if w != "before" and not 0 < float(w) <= 4:
            raise SystemExit(f"--windows takes 'before' or numbers in (0, 4], got {w!r}")
    run(
        args.agents,
        args.k,
        args.chunks,
        args.fix_fractions,
        args.windows,
        args.dim,
        args.state,
        args.repeats,
        args.trajectories,
        args.run,
        args.step,
    )


if __name__ == "__main__":
    main()
