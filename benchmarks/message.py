"""Speed of the message-passing controller's step (issue #41) beside the set model's.

Usage: python benchmarks/message.py [--threads 1] [--agents 30 10000 100000] [--rounds 300]

Cases, all freshly initialised basic models with the shipped view (K = 24 tokens within
radius 20, geo phi inputs): the set model (``set``), and message models of M rounds and
width W 16 (``message-M``; ``+carry``: with the carried state). Speed does not depend on
the weights. Each figure is the median (and minimum) wall time of one call of the step
compiled ahead of time with the weights built in
(:func:`neuroflock.controllers.dnc.compile_step`), synchronous dispatch, the cases
called round robin after a warm-up (so a noisy machine's slow spells hit all alike):
compare them as ratios within one run. Flocks: ``_flock.one_flock`` (30 agents: the
basic scenario's start; larger: uniform at SPEC's density). ``--threads N`` pins XLA
to N threads (the script re-executes itself).
"""

from __future__ import annotations

import argparse
import os

from _flock import one_flock, round_robin
from _pin import pin_threads

TOKENS = 24
RADIUS = 20.0


def _cases(state, rounds: list[int]) -> dict:
    """name -> (compiled step as ``step(params, state, carry)``, params (None), carry)."""
    import numpy as np

    from neuroflock.controllers.dnc import compile_step, make_dnc
    from neuroflock.controllers.message import make_message, message_params
    from neuroflock.learning import message, models
    from neuroflock.learning.features import feature_size
    from neuroflock.learning.modelio import Normalizer, TrainedModel
    from neuroflock.learning.tokens import hazard_tokens
    from neuroflock.scenarios import get_scenario

    scen = get_scenario("basic")
    f = feature_size(scen, TOKENS, "tokens")
    ones = Normalizer(np.zeros(f, np.float32), np.ones(f, np.float32), 1e-3)
    out = Normalizer(np.zeros(2, np.float32), np.ones(2, np.float32), 1e-3)
    meta = {
        "features": {"encoding": "tokens", "neighbors": TOKENS, "size": f, "radius": RADIUS},
        "scenario": {"name": "basic", "dim": 2},
        "plant": {"amax": 1.5},
    }
    spec = models.set_spec(f, 2, tokens=TOKENS, phi_inputs="geo")
    model = TrainedModel(spec, models.to_tensors(models.init_params(spec)), ones, out, meta)
    built = {"set": make_dnc(model, scen, 1.5)}
    for m in rounds:
        for carry in (False, True):
            ms = message.MessageSpec(
                f, 2, TOKENS, rounds=m, width=16, carry=carry, hazard_tokens=hazard_tokens(scen)
            )
            params = message_params(message.init_params(ms), (0.0, 1.0), (0.0, 1.0))
            built[f"message-{m}{'+carry' if carry else ''}"] = (
                make_message(ms, scen, RADIUS, 1.5),
                params,
            )
    cases = {}
    for name, (ctrl, params) in built.items():
        step = compile_step(ctrl, params, state)
        cases[name] = (lambda _p, s, c, step=step: step(s, c), None, ctrl.init(params, state))
    return cases


def run(agents: list[int], rounds: int, threads: int, msg_rounds: list[int]) -> None:
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    pinned = f"XLA threads pinned to {threads}" if threads else "XLA on all cores"
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, {pinned}, sync dispatch, K {TOKENS}")
    for n in agents:
        state = one_flock(n)
        reps = rounds if n <= 30 else max(5, rounds // (30 if n <= 10_000 else 100))
        times = round_robin(_cases(state, msg_rounds), state, reps)
        base = times["set"][0]
        for name, (sec, best) in times.items():
            print(
                f"{name:16s} {n:7d} agents: median {1e6 * sec:12.1f} us per control step "
                f"({1 / sec:8.1f} steps/s; min {1e6 * best:.1f} us; {sec / base:.2f}x set; "
                f"{reps} calls)",
                flush=True,
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=300, help="timed calls per case at 30 agents")
    ap.add_argument("--threads", type=int, default=0, help="pin XLA to N threads (0: all)")
    ap.add_argument("--agents", type=int, nargs="+", default=[30, 10_000, 100_000])
    ap.add_argument("--message-rounds", type=int, nargs="+", default=[2], help="M values")
    args = ap.parse_args()
    pin_threads(args.threads)
    run(args.agents, args.rounds, args.threads, args.message_rounds)


if __name__ == "__main__":
    main()
