"""Do several training seeds in one program (``jax.vmap`` over seeds) cost less than
one program per seed? Milliseconds per optimiser step of the paper's 2D DNN.

Usage: python benchmarks/train_seeds.py [--seeds 3] [--steps 400] [--repeats 5]
       [--threads 1]

Times the training epoch of ``neuroflock.workflows.train.make_epoch`` (minibatches of
500 drawn from 200,000 synthetic samples of the obstacles layout, 38 features, Adam)
for one model, and the same epoch vmapped over ``--seeds`` models (their own initial
weights and minibatch draws, the data shared), and prints the median of ``--repeats``
epochs each (compile excluded by a warm-up epoch) and the ratio of the vmapped epoch to
``--seeds`` single epochs. A ratio well under 1 would make a multi-seed trainer pay; at
1 the seeds may as well run one after the other. XLA uses every core unless
``--threads N`` pins it (the flag re-executes the script with XLA_FLAGS set, as it is
read when JAX starts).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time


def _median_seconds(fn, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn(0))  # compile
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(r + 1))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(seeds: int, steps: int, repeats: int) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from neuroflock.learning import models
    from neuroflock.workflows.train.config import TrainConfig
    from neuroflock.workflows.train.epoch import Adam, make_epoch

    spec = TrainConfig().spec(38, 2)
    opt = Adam(1e-3, 0.9, 0.999, 1e-8)
    epoch = make_epoch(spec, opt, 500, 0, steps)
    rng = np.random.default_rng(0)
    X = jnp.asarray(rng.normal(size=(200_000, 38)).astype(np.float32))
    Y = jnp.asarray(rng.normal(size=(200_000, 2)).astype(np.float32))

    params = models.init_params(spec, 0)
    opt_state = opt.transform().init(params)
    one = jax.jit(lambda r: epoch(params, opt_state, jax.random.key(r), X, Y)[2])

    stacked = [models.init_params(spec, s) for s in range(seeds)]
    p_all = jax.tree.map(lambda *a: jnp.stack(a), *stacked)
    o_all = jax.vmap(opt.transform().init)(p_all)
    batched = jax.vmap(epoch, in_axes=(0, 0, 0, None, None))

    def many(r):
        keys = jax.random.split(jax.random.key(r), seeds)
        return batched(p_all, o_all, keys, X, Y)[2]

    many = jax.jit(many)
    t1 = _median_seconds(one, repeats)
    tk = _median_seconds(many, repeats)
    print(f"one model:        {1e3 * t1 / steps:7.3f} ms per optimiser step")
    print(f"{seeds} seeds, vmapped: {1e3 * tk / steps:7.3f} ms per step of all {seeds}")
    print(f"vmapped / {seeds} single: {tk / (seeds * t1):.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="XLA CPU threads (0: all)")
    args = ap.parse_args()
    if args.threads and os.environ.get("NEUROFLOCK_BENCH_THREADS") != str(args.threads):
        flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        env = {**os.environ, "XLA_FLAGS": flags, "NEUROFLOCK_BENCH_THREADS": str(args.threads)}
        if args.threads != 1:
            env["XLA_FLAGS"] = f"intra_op_parallelism_threads={args.threads}"
        sys.exit(subprocess.call([sys.executable, *sys.argv], env=env))
    run(args.seeds, args.steps, args.repeats)


if __name__ == "__main__":
    main()
