"""What would a perfect exchange buy? Oracles of flock-level information (issue #41).

Usage: python studies/oracles.py --config CONFIG [--model basic-set]
       [--oracles none cmpc pull:0.003:0.003 shift:1] [--agents 30] [--runs 20]
       [--seed 0] [--time 100] [--set key=value ...]

Flies the scenario of ``CONFIG`` (a paper config, ``--set`` overrides as the CLI's)
with CMPC, then with the learned controller ``dnc:MODEL`` under each oracle, all on
the same initial states (the same seed, runs and agents), and prints one row each:
final components (mean, and the fraction of runs in one piece), diameter D, VC, IC,
OC / PC where the scenario has them. The oracles give every agent, each control step,
a quantity a perfect exchange over the whole flock would deliver, and use it in the
simplest way that needs no training:

- ``none``: the learned controller alone.
- ``pull:GC:GV``: its acceleration plus ``GC u_c + GV u_v``, ``u_c`` toward the true
  centroid and ``u_v`` toward the true mean velocity, each ``x / max(|x|, 1)`` (unit
  length beyond one unit) [length/time^2]: the reach oracle of
  ``studies/contraction.py``, with the velocity term added.
- ``shift:BETA``: every agent's acceleration shifted by ``BETA (abar_cmpc - abar)``,
  ``abar_cmpc`` the flock mean of CMPC's accelerations on the same state (CMPC runs
  beside the learner, with its own warm start) and ``abar`` the learner's own flock
  mean: at BETA 1 the flock's mean command is CMPC's (around the predator, CMPC's
  escape), the agents' differences from it their own. The agreement oracle.
- ``blend:BETA``: ``(1 - BETA) a_i + BETA abar_cmpc``: the learner's command pulled
  toward CMPC's flock-mean command itself (at 1 every agent applies the same mean).
- ``mix:BETA``: ``(1 - BETA) a_i + BETA a_i_cmpc``, each agent's command pulled toward
  CMPC's own for that agent: not an exchange but the yardstick of how much of CMPC's
  per-agent decision the learner lacks (at 1 it is CMPC).

All are wrappers of this study only, not controllers of the package
(docs/message_passing.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time as clock
from typing import Any

import jax.numpy as jnp
import numpy as np

from neuroflock import simulate
from neuroflock.controllers import base as controllers
from neuroflock.core.config import load_config, override
from neuroflock.core.state import Array, FlockState


def _unit1(x: Array) -> Array:
    """``x / max(|x|, 1)`` over the last axis (unit length beyond one unit)."""
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1.0)


@dataclasses.dataclass(frozen=True)
class Oracled:
    """``inner``'s accelerations ``(B, n, d)`` with one oracle's flock-level quantity.

    ``kind`` is ``pull`` (``a`` = centroid gain, ``b`` = mean-velocity gain), ``shift``,
    ``blend`` or ``mix`` (``a`` = BETA; ``teacher`` runs beside it). The carry is
    ``(inner carry, teacher carry or ())``.
    """

    inner: Any
    kind: str
    a: float
    b: float = 0.0
    teacher: Any = None
    name: str = "oracled"

    def init(self, params: tuple, state: FlockState) -> tuple:
        t = () if self.teacher is None else self.teacher.init(params[1], state)
        return (self.inner.init(params[0], state), t)

    def step(self, params: tuple, state: FlockState, carry: tuple) -> tuple[Array, tuple]:
        acc, inner = self.inner.step(params[0], state, carry[0])
        if self.kind == "pull":
            c = jnp.mean(state.pos, axis=1, keepdims=True)
            v = jnp.mean(state.vel, axis=1, keepdims=True)
            acc = acc + self.a * _unit1(c - state.pos) + self.b * _unit1(v - state.vel)
            return acc, (inner, carry[1])
        t_acc, t_carry = self.teacher.step(params[1], state, carry[1])
        t_mean = jnp.mean(t_acc, axis=1, keepdims=True)
        if self.kind == "shift":
            acc = acc + self.a * (t_mean - jnp.mean(acc, axis=1, keepdims=True))
        elif self.kind == "mix":
            acc = (1.0 - self.a) * acc + self.a * t_acc
        else:
            acc = (1.0 - self.a) * acc + self.a * t_mean
        return acc, (inner, t_carry)


def parse_oracle(text: str) -> tuple[str, float, float]:
    """An oracle argument (see the module docstring) -> (kind, a, b)."""
    kind, *vals = text.split(":")
    need = {"none": 0, "cmpc": 0, "pull": 2, "shift": 1, "blend": 1, "mix": 1}
    if kind not in need or len(vals) != need[kind]:
        raise ValueError(f"oracle {text!r}: none, cmpc, pull:GC:GV, shift:, blend: or mix:BETA")
    nums = [float(v) for v in vals] + [0.0, 0.0]
    return kind, nums[0], nums[1]


def run_one(cfg: Any, kind: str, a: float, b: float) -> Any:
    """The metrics of ``cfg`` flown by CMPC (``kind`` cmpc) or the oracled learner."""
    if kind == "cmpc":
        return simulate(dataclasses.replace(cfg, controller="cmpc", model="")).metrics
    factory = controllers._REGISTRY["dnc"]
    teach = controllers._REGISTRY["cmpc"]

    def oracled(c: Any, scen: Any) -> tuple[Any, Any]:
        inner, params = factory(c, scen)
        if kind == "none":
            return inner, params
        teacher, t_params = teach(c, scen) if kind in ("shift", "blend", "mix") else (None, ())
        return Oracled(inner, kind, a, b, teacher), (params, t_params)

    controllers._REGISTRY["dnc"] = oracled
    try:
        return simulate(cfg).metrics
    finally:
        controllers._REGISTRY["dnc"] = factory


def row(label: str, m: Any, seconds: float) -> str:
    """One markdown row of ``m`` (a :class:`~neuroflock.spatial.metrics.Metrics`)."""
    comp = np.asarray(m.per_run["components_final"])
    hazard = f"{100 * m.oc_rate:.2f}% / {100 * m.pc_rate:.2f}%"
    reached = m.target_arrived_fraction
    return (
        f"| {label} | {m.components_final_mean:.2f} | {np.mean(comp == 1):.2f} | "
        f"{m.final_diameter_mean:.2f} ({m.final_diameter_sd:.2f}) | {m.final_vc_mean:.4f} | "
        f"{100 * m.ic_rate:.2f}% | {hazard} | "
        f"{'-' if reached is None else f'{reached:.2f}'} | {seconds:.0f} |"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--model", default="basic-set")
    ap.add_argument("--oracles", nargs="+", default=["cmpc", "none", "pull:0.003:0.003"])
    ap.add_argument("--agents", type=int, default=0, help="0: the config's")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time", type=float, default=100.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    try:
        oracles = [(o, *parse_oracle(o)) for o in args.oracles]
    except ValueError as e:
        print(f"neuroflock: error: {e}", file=sys.stderr)
        return 2
    over: dict[str, Any] = {
        "runs": args.runs,
        "seed": args.seed,
        "time": args.time,
        "record.final_only": True,
    }
    if args.agents:
        over["scenario.agents"] = args.agents
    for kv in args.set:
        key, _, value = kv.partition("=")
        over[key] = value
    cfg = override(load_config(args.config), over)
    cfg = dataclasses.replace(cfg, controller="dnc", model=args.model)
    print(
        f"{args.config}, dnc:{args.model}, {cfg.scenario.agents} agents, {args.runs} runs "
        f"of seed {args.seed}, {args.time:g} time units"
    )
    print("| oracle | components | one piece | D (SD) | VC | IC | OC / PC | reached | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, kind, a, b in oracles:
        t0 = clock.perf_counter()
        m = run_one(cfg, kind, a, b)
        print(row(label, m, clock.perf_counter() - t0), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
