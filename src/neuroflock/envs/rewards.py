"""Per-agent rewards and per-flock metrics of the environments (JAX, jittable).

The reward of agent i after a control step is the negated per-agent objective of the
scenario, as the distributed MPC evaluates it (:class:`~neuroflock.controllers.mpc.DMPC`,
paper Eq. 6 and 8: agent i's restriction of the scenario's cost terms to itself and its
sensed neighbourhood, :func:`~neuroflock.costs.base.agent_cost`, with DMPC's weights)
on the state the step reached, minus the control effort ``lam |a_i|^2`` of the command,
minus a fixed penalty per event the step ended in:

.. math::
    r_i = -\\big(J^D_i(p') + \\lambda \\|a_i\\|^2\\big)
          - c_{col} [\\min_j \\|p'_i - p'_j\\| < d_{min}]
          - c_{obs} [\\min_k \\mathrm{dist}(p'_i, o_k) < d_{min}]
          - c_{pred} [\\|p'_i - p^{pred}\\| < d^{pred}_{min}]

Units: cost terms in length^2 (cohesion, separation, target) or the penalty's units
(rho times length for the exact form), effort in length^2 / time^4 times lam. The
events are those of the metrics (:mod:`neuroflock.spatial.metrics`): strictly closer than
the thresholds, an agent inside an obstacle counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from neuroflock.controllers.mpc import DMPC
from neuroflock.core.geometry import FAR as GEOMETRY_FAR
from neuroflock.core.geometry import signed_distance
from neuroflock.core.state import Array, FlockState
from neuroflock.costs.base import FAR, agent_cost, agent_map
from neuroflock.spatial.neighbors import gather

EVENTS: tuple[str, ...] = ("collision", "obstacle", "predator", "target")
"""What ``terminate_on`` may name: the three penalised events and the target reached."""


@dataclass(frozen=True)
class Penalties:
    """Reward subtracted per agent and event (units of the objective)."""

    collision: float = 10.0
    obstacle: float = 10.0
    predator: float = 10.0


def neighbour_positions(dmpc: DMPC, pos: Array) -> tuple[Array, Array, Array | None]:
    """Each agent's sensed neighbourhood as DMPC chooses it, at positions ``pos (B, n, d)``.

    Returns ``(idx (B, n, S), nbr (B, n, S, d), mask (B, n, S) or None)``: slots nearest
    first; a slot without a neighbour holds a point :data:`~neuroflock.costs.base.FAR`
    away along x (where DMPC parks it), so short-range terms never see it.
    """
    idx, mask = dmpc.neighbourhood(pos)
    nbr = gather(pos, idx)
    if mask is not None:
        far = jnp.zeros((pos.shape[-1],), pos.dtype).at[0].set(FAR)
        nbr = jnp.where(mask[..., None], nbr, pos[:, :, None] + far)
    return idx, nbr, mask


def agent_objective(dmpc: DMPC, state: FlockState, nbr: Array, mask: Array | None) -> Array:
    """``(B, n)``: every agent's stage cost :math:`J^D_i` at ``state`` (no effort), over
    the neighbourhood ``nbr``, ``mask`` of :func:`neighbour_positions`."""
    b, n = state.pos.shape[:2]
    # Every agent sees the predator where it is (P = 0 or 1 rows).
    q = jnp.broadcast_to(state.pred_pos[:, None], (b, n, *state.pred_pos.shape[1:]))
    w = dmpc.cost_weights
    per = agent_map(
        lambda p, nb, world: agent_cost(dmpc.terms, p, nb, world, w),
        dmpc.neighbors if dmpc.cohesion_nearest else 0,
    )
    return per(state.pos[None], nbr[None], q[None], state.obstacles, state.target, mask)[0]


def events(state: FlockState, near: Array, dmin: float, dpred_min: float) -> dict[str, Array]:
    """Per-agent events ``(B, n)`` bool at ``state``: ``collision`` (the nearest other
    agent, at ``near (B, n, d)``, closer than dmin), ``obstacle``
    (signed distance to some obstacle below dmin), ``predator`` (closer than dpred_min to
    a predator); and each flock's smallest of those distances ``(B,)`` (length)."""
    pos = state.pos
    d_near = jnp.sqrt(jnp.sum((pos - near) ** 2, axis=-1))
    if state.obstacles.shape[1]:
        d_obs = jnp.min(signed_distance(pos, state.obstacles, xp=jnp), axis=-1)
    else:
        d_obs = jnp.full(pos.shape[:2], GEOMETRY_FAR, pos.dtype)
    if state.pred_pos.shape[1]:
        dp = pos[:, :, None] - state.pred_pos[:, None]
        d_pred = jnp.min(jnp.sqrt(jnp.sum(dp * dp, axis=-1)), axis=-1)
    else:
        d_pred = jnp.full(pos.shape[:2], GEOMETRY_FAR, pos.dtype)
    return {
        "collision": d_near < dmin,
        "obstacle": d_obs < dmin,
        "predator": d_pred < dpred_min,
        "min_distance": jnp.min(d_near, axis=-1),
        "min_obstacle_distance": jnp.min(d_obs, axis=-1),
        "min_predator_distance": jnp.min(d_pred, axis=-1),
    }


def agent_rewards(
    dmpc: DMPC, state: FlockState, acc: Array, penalties: Penalties
) -> tuple[Array, Array, dict[str, Array], Array]:
    """``(reward (B, n), objective (B, n), events, idx)`` after a step that commanded
    ``acc (B, n, d)`` and reached ``state``: the events of :func:`events`, and the
    neighbourhood's slots ``idx (B, n, S)`` (nearest first; computed once for all)."""
    idx, nbr, mask = neighbour_positions(dmpc, state.pos)
    # Slot 0 is always the nearest other agent (inside the mask, never parked).
    ev = events(state, nbr[:, :, 0], dmpc.weights.dmin, dmpc.weights.dpred_min)
    cost = agent_objective(dmpc, state, nbr, mask)
    effort = dmpc.cost_weights.lam * jnp.sum(acc * acc, axis=-1)
    dt = cost.dtype
    penalty = (
        penalties.collision * ev["collision"].astype(dt)
        + penalties.obstacle * ev["obstacle"].astype(dt)
        + penalties.predator * ev["predator"].astype(dt)
    )
    return -(cost + effort) - penalty, cost, ev, idx


def flock_metrics(state: FlockState) -> dict[str, Array]:
    """The project's per-state metrics of every flock, ``(B,)`` each: ``diameter``
    D (length) and velocity convergence ``vc`` (length^2 / time^2), as
    :mod:`neuroflock.spatial.metrics` defines them."""
    d2 = sum((p[:, :, None] - p[:, None]) ** 2 for p in jnp.moveaxis(state.pos, -1, 0))
    diameter = jnp.sqrt(jnp.max(d2, axis=(1, 2)))
    dev = state.vel - jnp.mean(state.vel, axis=1, keepdims=True)
    vc = jnp.mean(jnp.sum(dev * dev, axis=-1), axis=-1)
    return {"diameter": diameter, "vc": vc}
