"""Does a contraction signal from beyond the view hold a large flock together?

Usage: python studies/contraction.py [--controller dnc:basic-set | reynolds]
       [--gains 0 0.003] [--estimate oracle | flood | diffuse | consensus] [--hops-k 8]
       [--forget 0.05] [--iters 10]
       [--agents 10000] [--runs 2]
       [--seed 0] [--time 100] [--config src/neuroflock/configs/paper/table1_basic.toml]

Flies the basic scenario (the paper's Table I config) with the controller's
acceleration plus ``gain * u``, ``u`` pointing from the agent to an estimate ``c`` of
the flock's centroid, ``u = (c - p) / max(|c - p|, 1)`` (unit length beyond one length
unit) [length/time^2], and prints per gain the evaluation's columns: final components
(agents joined closer than ``scenario.r``), diameter D, velocity convergence VC, IC.

``--estimate oracle``: the true centroid (every agent knows it: an upper bound on what
shared information can buy). ``--estimate flood``: a distributed estimate, the centre
of a bounding box that each agent holds and, every control step, sets to the extremes
of its own position and its ``--hops-k`` nearest neighbours' boxes, each box advected
by its holder's velocity over the control step and shrunk by ``--forget`` per side
(so a contracting flock's box follows it); it needs about one control step per hop to
cross the flock. ``--estimate diffuse``: each agent's estimate is the mean of its
``--hops-k`` nearest neighbours' estimates, advected likewise, mixed with its own
position at weight ``--forget`` (starting at its own position). ``--estimate
consensus``: dynamic average consensus, the estimate moved with the agent each control
step, then ``--iters`` rounds of averaging over itself and its ``--hops-k`` nearest
neighbours (``--iters`` messages per step). All are the run-time
wrapper of this study only, not a controller of the package (docs/results.md, "Why
10,000 agents come apart").
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any

import jax
import jax.numpy as jnp

from neuroflock import simulate
from neuroflock.controllers import base as controllers
from neuroflock.core.config import load_config, override
from neuroflock.core.state import Array, FlockState
from neuroflock.spatial.neighbors import gather, knn


@dataclasses.dataclass(frozen=True)
class Pulled:
    """``inner``'s acceleration plus ``gain`` toward an estimate of the flock's centroid.

    The carry is ``(inner carry, lo (B, n, d), hi (B, n, d))``: each agent's box
    (``flood``), its estimate and the position it last moved it with (``consensus``),
    its estimate twice (``diffuse``); unused by ``oracle``.
    """

    inner: Any
    gain: float
    estimate: str
    hops_k: int
    forget: float
    hold: float  # time of one control step [time]: the boxes are advected over it
    iters: int = 1  # consensus: averaging rounds per control step
    name: str = "pulled"

    def init(self, params: Any, state: FlockState) -> tuple:
        return (self.inner.init(params, state), state.pos, state.pos)

    def step(self, params: Any, state: FlockState, carry: tuple) -> tuple[Array, tuple]:
        inner, lo, hi = carry
        acc, inner = self.inner.step(params, state, inner)
        # The same neighbours carry every estimate's messages.
        idx = None if self.estimate == "oracle" else knn(state.pos, self.hops_k)
        if self.estimate == "oracle":
            c = jnp.mean(state.pos, axis=1, keepdims=True)
        elif self.estimate == "consensus":
            # Dynamic average consensus: lo holds the estimate, hi the position it was
            # last moved with; `iters` rounds of averaging over self and the kNN.
            est = lo + (state.pos - hi)

            def round_(_: int, e: Array) -> Array:
                return (e + jnp.sum(gather(e, idx), axis=2)) / (self.hops_k + 1)

            lo = jax.lax.fori_loop(0, self.iters, round_, est)
            hi = state.pos
            c = lo
        elif self.estimate == "diffuse":
            # lo holds the estimate: the neighbours' estimates, advected, mixed with
            # the agent's own position at weight eps (= forget here).
            near = jnp.mean(gather(lo + state.vel * self.hold, idx), axis=2)
            lo = hi = (1 - self.forget) * near + self.forget * state.pos
            c = lo
        else:
            shift = state.vel * self.hold
            lo_n = jnp.min(gather(lo + shift, idx), axis=2)
            hi_n = jnp.max(gather(hi + shift, idx), axis=2)
            lo = jnp.minimum(state.pos, jnp.minimum(lo + shift, lo_n) + self.forget)
            hi = jnp.maximum(state.pos, jnp.maximum(hi + shift, hi_n) - self.forget)
            c = (lo + hi) / 2
        d = c - state.pos
        u = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1.0)
        return acc + self.gain * u, (inner, lo, hi)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="dnc:basic-set")
    ap.add_argument("--gains", type=float, nargs="+", default=[0.0, 0.003])
    ap.add_argument(
        "--estimate", choices=["oracle", "flood", "diffuse", "consensus"], default="oracle"
    )
    ap.add_argument("--hops-k", type=int, default=8)
    ap.add_argument(
        "--forget",
        type=float,
        default=0.05,
        help="flood: box shrink per step [length]; diffuse: eps",
    )
    ap.add_argument("--iters", type=int, default=10, help="consensus: rounds per step")
    ap.add_argument("--agents", type=int, default=10_000)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time", type=float, default=100.0)
    ap.add_argument("--config", default="src/neuroflock/configs/paper/table1_basic.toml")
    args = ap.parse_args()
    if any(g < 0 for g in args.gains):
        print("error: --gains must be >= 0", file=sys.stderr)
        return 2
    name, _, model = args.controller.partition(":")
    if name not in ("dnc", "reynolds") or (name == "dnc") != bool(model):
        print("error: --controller is reynolds or dnc:MODEL", file=sys.stderr)
        return 2
    cfg = load_config(args.config)
    cfg = override(
        cfg,
        {
            "scenario.agents": args.agents,
            "runs": args.runs,
            "seed": args.seed,
            "time": args.time,
            "record.final_only": True,
        },
    )
    cfg = dataclasses.replace(cfg, controller=name, model=model)
    factory = controllers._REGISTRY[name]
    print(
        f"{args.controller}, {args.agents} agents, {args.runs} runs of seed {args.seed}, "
        f"{args.time:g} time units, estimate {args.estimate}"
    )
    print("| gain | components | D | VC | IC |")
    print("|---|---|---|---|---|")
    try:
        for gain in args.gains:

            def pulled(c: Any, scen: Any, gain: float = gain) -> tuple[Any, Any]:
                inner, params = factory(c, scen)
                hold = c.plant.dt * c.plant.eta
                return Pulled(
                    inner, gain, args.estimate, args.hops_k, args.forget, hold, args.iters
                ), params

            controllers._REGISTRY[name] = pulled
            m = simulate(cfg).metrics
            print(
                f"| {gain:g} | {m.components_final_mean:.2f} | {m.final_diameter_mean:.1f} | "
                f"{m.final_vc_mean:.4f} | {100 * m.ic_rate:.2f}% |",
                flush=True,
            )
    finally:
        controllers._REGISTRY[name] = factory
    return 0


if __name__ == "__main__":
    sys.exit(main())
