"""Cost of a perturbed control step (issue #42): distributed controllers, perturbed
against unperturbed, at 30 and 10,000 agents.

Usage: python benchmarks/perturbed_step.py [--agents 30 10000] [--repeats 300]
    [--threads 1] [--controllers reynolds dnc:basic-set dnc:basic-dnn] [--view 16]

Each controller is built the way a simulation builds it, by
:func:`neuroflock.controllers.make_controller` from a run config with a ``[perturb]``
section (so the wrappers of ``controllers/perturb.py`` and
``controllers/disturbance.py`` are the ones users fly), and each figure is one call of
``controller.step(params, state, carry)`` compiled ahead of time (compile time
excluded), with the carry from ``controller.init`` (the delay buffer's update
included), on one flock, with synchronous dispatch, after a warm-up call. The
perturbations of one (agents, controller) are timed round-robin in the same loop as
its unperturbed step, one call of each per round, so a ratio is not a load change on
a shared machine. Printed per case: median (and min) microseconds per step, steps per
second, and the ratio of the median to the unperturbed one. ``--repeats`` rounds at 30
agents, ``max(5, repeats // 30)`` at more. Large flocks are uniform in a square of
side ``30 sqrt(n / 30)`` (SPEC's initial density), as ``benchmarks/set.py`` builds
them. ``--threads N`` pins XLA to N threads (the script re-executes itself; 0: all).

Perturbations (the wind's observer gain is docs/robustness.md's 0.5):

- ``noise 0.2``: ``pos_noise = vel_noise = 0.2``;
- ``delay 2``; ``delay 2 + cv``: with ``predict = "constant_velocity"``;
- ``dropout 0.1``;
- ``wind 0.3 + observer``: ``wind = 0.3``, ``observer = 0.5``;
- ``combined``: noise 0.2, delay 2, dropout 0.1 and wind 0.1.
"""

from __future__ import annotations

import argparse
import os
import time

from _flock import one_flock, round_robin
from _pin import pin_threads

PERTURBATIONS: dict[str, dict[str, float | int | str]] = {
    "none": {},
    "noise 0.2": {"pos_noise": 0.2, "vel_noise": 0.2},
    "delay 2": {"delay": 2},
    "delay 2 + cv": {"delay": 2, "predict": "constant_velocity"},
    "dropout 0.1": {"dropout": 0.1},
    "wind 0.3 + observer": {"wind": 0.3, "observer": 0.5},
    "combined": {"pos_noise": 0.2, "vel_noise": 0.2, "delay": 2, "dropout": 0.1, "wind": 0.1},
}
"""``[perturb]`` fields of each case; ``none`` is the unperturbed step."""


def _compiled(name: str, agents: int, view: int, fields: dict, state):
    """``(step, params, carry)``: controller ``name`` (``reynolds`` or ``dnc:MODEL``) as
    a run of ``agents`` agents with ``[perturb] fields`` builds it, its step compiled."""
    import jax

    from neuroflock.controllers import make_controller
    from neuroflock.core.config import PerturbConfig, RunConfig, ScenarioConfig
    from neuroflock.scenarios import get_scenario

    controller, _, model = name.partition(":")
    cfg = RunConfig(
        scenario=ScenarioConfig(agents=agents),
        controller=controller,
        model=model,
        runs=1,
        perturb=PerturbConfig(view=view, **fields),
    )
    ctrl, params = make_controller(cfg, get_scenario("basic"))
    carry = ctrl.init(params, state)
    step = jax.jit(ctrl.step).lower(params, state, carry).compile()
    return step, params, carry


def run(agents: list[int], repeats: int, threads: int, controllers: list[str], view: int) -> None:
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    pinned = f"XLA threads pinned to {threads}" if threads else "XLA on all cores"
    print(
        f"jax {jax.__version__}, {os.cpu_count()} CPUs, {pinned}, sync dispatch, "
        f"one flock, view {view}"
    )
    print(
        f"{'agents':>7s} {'controller':15s} {'perturbation':20s} {'median us':>12s} "
        f"{'min us':>12s} {'steps/s':>9s} {'ratio':>6s}"
    )
    for n in agents:
        state = one_flock(n)
        rounds = repeats if n <= 30 else max(5, repeats // 30)
        for name in controllers:
            t0 = time.perf_counter()
            cases = {
                key: _compiled(name, n, view, fields, state)
                for key, fields in PERTURBATIONS.items()
            }
            built = time.perf_counter() - t0
            res = round_robin(cases, state, rounds)
            base = res["none"][0]
            for key, (med, best) in res.items():
                print(
                    f"{n:7d} {name:15s} {key:20s} {1e6 * med:12.1f} {1e6 * best:12.1f} "
                    f"{1 / med:9.1f} {med / base:6.2f}",
                    flush=True,
                )
            print(f"# {name} at {n} agents: {rounds} rounds, built and compiled in {built:.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[30, 10_000])
    ap.add_argument("--repeats", type=int, default=300, help="rounds at 30 agents")
    ap.add_argument("--threads", type=int, default=1, help="pin XLA to N threads (0: all)")
    ap.add_argument(
        "--controllers",
        nargs="+",
        default=["reynolds", "dnc:basic-set", "dnc:basic-dnn"],
        help="reynolds, dnc:MODEL (e.g. dnc:basic-dnn)",
    )
    ap.add_argument("--view", type=int, default=16, help="[perturb] view (candidates sensed)")
    args = ap.parse_args()
    pin_threads(args.threads)
    run(args.agents, args.repeats, args.threads, args.controllers, args.view)


if __name__ == "__main__":
    main()
