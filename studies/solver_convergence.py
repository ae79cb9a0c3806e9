"""How far is CMPC's applied action from a converged solve of the same problem?

Takes formed flocks from a dataset (runs x chosen control steps), solves each state's
CMPC problem cold with several solver settings, and prints per setting the mean cost
and the RMS of the first action, then the RMS difference between every pair of
settings and against the dataset's labels. Large differences between settings that
reach similar costs mean the applied action is set by the solver's path, not by the
state (docs/learning.md).

Usage::

    python studies/learnability.py --runs 12 --out runs/learn/base   # the dataset
    python studies/solver_convergence.py runs/learn/base --steps 20,100,200
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

SETTINGS = {
    "adam 25 (default, cold)": {"cmpc.warm_start": False},
    "adam 400": {"cmpc.warm_start": False, "cmpc.iterations": 400, "cmpc.decay": 1e-3},
    "adam 2000": {"cmpc.warm_start": False, "cmpc.iterations": 2000, "cmpc.decay": 1e-4},
    "adaptive 2000": {
        "cmpc.warm_start": False,
        "cmpc.iterations": 2000,
        "cmpc.rule": "adaptive",
        "cmpc.step": 1e-3,
    },
    "fixed 4000": {
        "cmpc.warm_start": False,
        "cmpc.iterations": 4000,
        "cmpc.rule": "fixed",
        "cmpc.step": 2e-3,
        "cmpc.decay": 1.0,
    },
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="dataset folder (neuroflock generate)")
    ap.add_argument("--steps", default="20,100,200", help="control steps to take states at")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from neuroflock.controllers import make_controller
    from neuroflock.core.config import override
    from neuroflock.scenarios import get_scenario, initial_state
    from neuroflock.workflows.dataset.reader import open_dataset

    ds = open_dataset(args.data)
    steps = [int(k) for k in args.steps.split(",")]
    pos, vel, lab = (np.asarray(a) for a in (ds.pos, ds.vel, ds.labels))
    p = np.concatenate([pos[:, k] for k in steps])
    v = np.concatenate([vel[:, k] for k in steps])
    labels = np.concatenate([lab[:, k] for k in steps])
    base = dataclasses.replace(ds.config, runs=p.shape[0], first_run=0)
    scen = get_scenario(base.scenario.name)
    state = initial_state(base)
    state = dataclasses.replace(state, pos=jnp.asarray(p), vel=jnp.asarray(v))
    acts = {}
    for name, sets in SETTINGS.items():
        cfg = override(base, {"controller": "cmpc", **sets})
        ctrl, params = make_controller(cfg, scen)
        fn = jax.jit(lambda s, c=ctrl, q=params: c.step(q, s, c.init(q, s)))
        t0 = time.perf_counter()
        a, carry = fn(state)
        a = np.asarray(a)
        acts[name] = a
        print(
            f"{name:24s} cost {float(np.mean(np.asarray(carry.cost))):9.2f}  first-action RMS "
            f"{np.sqrt(np.mean(a**2)):.3f}  ({time.perf_counter() - t0:.1f} s with compile)"
        )
    names = list(acts)
    print("\nRMS difference of the first action (rows vs columns, last column: labels)")
    print(" " * 24 + "".join(f"{i:>10d}" for i in range(len(names))) + "    labels")
    for i, a in enumerate(names):
        row = "".join(f"{np.sqrt(np.mean((acts[a] - acts[b]) ** 2)):10.3f}" for b in names)
        print(f"{i} {a:22s}{row}{np.sqrt(np.mean((acts[a] - labels) ** 2)):10.3f}")


if __name__ == "__main__":
    main()
