"""The safety filter around a controller: its protocol wrapper, its config and its counts."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from neuroflock.controllers.safety.barrier import CBFFilter
from neuroflock.controllers.safety.fused import filter_accelerations, filter_slots, knn_once
from neuroflock.core.state import Array, FlockState

COUNT_KEYS: tuple[str, ...] = (
    "agent_steps",
    "modified_steps",
    "delta_acc_sum",
    "braking_steps",
    "infeasible_steps",
    "uncertified_steps",
)
"""Per-flock sums the filter keeps in its carry (see :func:`safety_summary`)."""

Controller = Any
"""Any controller of the protocol (``controllers.base``, which imports this module)."""
Params = Any
Carry = Any

SAFETY_SLOTS = {2: 12, 3: 24}
"""Neighbour slots of ``safety.neighbors = 0`` by dimension: a formed 3D flock holds more
than 12 agents within an agent's reach (basic3d-set: 18% of agent-steps uncertified
with 12, none with 24; docs/safety.md)."""

SAFETY_SEP = "@"
"""``NAME@FILTER`` flies a controller behind a safety filter (``reynolds@cbf``,
``dnc:MODEL@cbf``); ``+`` stays the ensemble's."""


@dataclass(frozen=True)
class SafetyFiltered:
    """``inner`` with every acceleration passed through the CBF filter ``filt``.

    Same protocol as any controller: the carry is ``(inner carry, counts)`` with the
    per-flock counts ``(B, len(COUNT_KEYS))`` summed over the control steps so far.
    """

    inner: Controller
    filt: CBFFilter

    @property
    def name(self) -> str:
        return f"{self.inner.name}+cbf"

    def init(self, params: Params, state: FlockState) -> Carry:
        counts = jnp.zeros((state.batch, len(COUNT_KEYS)), jnp.float32)
        return (self.inner.init(params, state), counts)

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]:
        inner_carry, counts = carry
        # A controller that reads kNN slots (a DNC: `knn_slots`) takes the filter's:
        # one kNN of the larger count serves both, since the first N slots of a kNN
        # of K >= N are the kNN of N (nearest first, ties by index: spatial/neighbors).
        own = getattr(self.inner, "knn_slots", 0)
        if own:
            idx = knn_once(state.pos, max(own, filter_slots(self.filt, state.agents)))
            acc, inner_carry = self.inner.step(params, state, inner_carry, idx=idx)
        else:
            idx = None
            acc, inner_carry = self.inner.step(params, state, inner_carry)
        safe, step_counts = filter_accelerations(self.filt, state, acc, idx)
        return safe, (inner_carry, counts + step_counts)


def make_filter(cfg: Any, scenario: Any) -> CBFFilter:
    """The :class:`CBFFilter` of a run config's ``safety`` section for ``scenario``."""
    s, p, sc = cfg.safety, cfg.plant, cfg.scenario
    return CBFFilter(
        dim=scenario.dim,
        dt=float(p.dt),
        eta=int(p.eta),
        vmax=float(p.vmax),
        amax=float(p.amax),
        dmin=float(sc.dmin),
        dpred_min=float(sc.dpred_min),
        margin=float(s.margin),
        gamma=float(s.gamma),
        neighbors=int(s.neighbors) or SAFETY_SLOTS[scenario.dim],
        iterations=int(s.iterations),
        obstacles=any(el.field == "obstacles" for el in scenario.elements),
        predator=bool(scenario.has_predator),
        pred_vmax=float(sc.predator_factor * p.vmax),
        pred_amax=float(sc.predator_factor * p.amax),
        pred_headway=float(s.predator_headway),
        pred_gamma=float(s.predator_gamma),
    )


def wrap(controller: Controller, cfg: Any, scenario: Any) -> Controller:
    """``controller`` behind the filter when ``cfg.safety.filter`` asks for one."""
    if cfg.safety.filter == "none":
        return controller
    return SafetyFiltered(controller, make_filter(cfg, scenario))


def safety_summary(counts: Any) -> dict[str, float]:
    """``metrics.json`` entries from the summed counts ``(B, len(COUNT_KEYS))``.

    ``modified_steps``: agent-control-steps whose acceleration the filter changed;
    ``mean_delta_acc``: mean ``|a - a_nom|`` over all agent-steps (acceleration units);
    ``braking_steps``: agent-steps that fell back to braking; ``infeasible_steps``:
    agent-steps where no candidate met every constraint (the hard ones still hold);
    ``uncertified_steps``: agent-steps with more agents in range than slots.
    """
    tot = np.asarray(counts, dtype=np.float64).sum(axis=0)
    c = dict(zip(COUNT_KEYS, tot, strict=True))
    steps = max(c["agent_steps"], 1.0)
    return {
        "safety_agent_steps": int(c["agent_steps"]),
        "modified_steps": int(c["modified_steps"]),
        "modified_fraction": float(c["modified_steps"] / steps),
        "mean_delta_acc": float(c["delta_acc_sum"] / steps),
        "braking_steps": int(c["braking_steps"]),
        "infeasible_steps": int(c["infeasible_steps"]),
        "uncertified_steps": int(c["uncertified_steps"]),
    }
