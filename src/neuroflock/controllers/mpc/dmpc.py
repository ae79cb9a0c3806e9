"""Distributed MPC (paper Sec. II-A, Eq. 10): every agent over its own sequence and its
sensed neighbours."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from neuroflock.controllers.base import register_controller
from neuroflock.controllers.mpc.objective import (
    Context,
    MPCBase,
    controller_fields,
)
from neuroflock.controllers.mpc.predator import constant_velocity, pursuit
from neuroflock.controllers.mpc.rollout import (
    rollout,
)
from neuroflock.core.config import RunConfig
from neuroflock.core.planar import Vec, planes
from neuroflock.core.planar import dot as _dot
from neuroflock.core.state import Array, FlockState
from neuroflock.costs.base import (
    FAR,
    CostTerm,
    CostWeights,
    Part,
    Planar,
    agent_cost,
    agent_map,
)
from neuroflock.scenarios import Scenario
from neuroflock.spatial.neighbors import gather, knn


@dataclass(frozen=True)
class DMPC(MPCBase):
    """Distributed MPC: every agent over its own sequence and its sensed neighbours.

    Costs per agent ``(B, n)``. Neighbours are chosen once per control step: the
    ``neighbors`` nearest now, and every other agent closer than ``sensing_radius``,
    in ``slots`` slots ordered nearest first (a slot beyond both holds no neighbour:
    masked, and parked :data:`~neuroflock.costs.base.FAR` away). They are predicted at
    zero acceleration (constant velocity), or with ``plan_sharing`` by their own
    previous plan shifted one control step (the usual fix in distributed MPC: agents
    broadcast their plans).

    The predator (``predator_model = "pursuit"``) is predicted by its own rule, the
    same :func:`pursuit` rollout CMPC uses, chasing the centroid each agent can
    estimate: the mean of its own constant-velocity path and its sensed neighbours'
    predicted paths. Each agent has its own predator path ``(T, B, n, P)``. Why that
    centroid: an agent senses only its neighbourhood, not the flock the predator
    chases; the estimate is exact where the neighbourhood is the flock, and elsewhere
    it lies between the agent and the true centroid, so it errs toward a predator
    heading at the agent (the safe side of dpred_min). The price, measured: agents near
    the predator give way early and the flock spreads around it and splits
    (docs/results.md, "DMPC in the predator scenario"). The agent's own part in the
    estimate is its constant-velocity path, not its plan, so the prediction stays
    independent of the decision variable (no gradient through the rule) and an agent
    cannot plan to steer the predator. ``predator_centroid = "flock"`` chases every
    agent's constant-velocity centroid instead (beyond local information: as if the
    flock shared it; it keeps the flock whole at a higher PC). ``constant_velocity``:
    the predator flies straight on (the old default; PC 70%).
    """

    neighbors: int = 5
    sensing_radius: float = 0.0
    slots: int = 0
    """Neighbour slots per agent (0: ``neighbors``); more than ``neighbors`` only with a
    sensing radius."""
    plan_sharing: bool = False
    predator_centroid: str = "sensed"
    """``sensed`` or ``flock``: the centroid the predicted predator chases (above)."""
    cohesion_nearest: bool = False
    """Cohesion over the ``neighbors`` nearest only (separation and collision over the
    whole sensed neighbourhood)."""
    name: str = "dmpc"

    def _cost_shape(self, b: int, n: int) -> tuple[int, ...]:
        return (b, n)

    def _problem_sum(self, a: Array) -> Array:
        return jnp.sum(a, axis=0)

    def neighbourhood(self, pos: Array) -> tuple[Array, Array | None]:
        """Neighbour slots ``(B, n, S)`` (indices, nearest first) and their mask.

        The mask ``(B, n, S)`` is True where the slot holds a neighbour: one of the
        ``neighbors`` nearest or closer than ``sensing_radius``; None when every slot
        does (no sensing radius).
        """
        slots = max(self.slots, self.neighbors) if self.sensing_radius > 0 else self.neighbors
        idx = knn(pos, slots)
        if slots == self.neighbors:
            return idx, None
        d2 = jnp.sum((gather(pos, idx) - pos[:, :, None]) ** 2, axis=-1)
        rank = jnp.arange(slots) < self.neighbors
        return idx, rank | (d2 < self.sensing_radius**2)

    def context(self, state: FlockState, plans: Array | None = None) -> Context:
        """:class:`Context` with the neighbours' predicted positions ``(T, B, n, S)``.

        ``plans``: every agent's previous solution shifted one control step
        ``(T, d, B, n)`` (:func:`warm_start`), used when ``plan_sharing``.
        """
        cdt = self.plant.eta * self.plant.dt
        idx, mask = self.neighbourhood(state.pos)
        if self.plan_sharing:
            if plans is None:
                plans = jnp.zeros((self.horizon, state.pos.shape[-1], *state.pos.shape[:2]))
            acc = tuple(plans[:, k] for k in range(plans.shape[1]))
            own, _ = rollout(planes(state.pos), planes(state.vel), acc, self.plant)  # (T, B, n)
            # (T, B, n) -> (T, B, n, S): each agent's neighbours' predicted positions.
            take = jax.vmap(jax.vmap(lambda q, i: q[i]), in_axes=(0, None))
            nbr = tuple(take(q, idx) for q in own)
        else:
            nbr = constant_velocity(
                planes(gather(state.pos, idx)), planes(gather(state.vel, idx)), self.horizon, cdt
            )
        mine = constant_velocity(planes(state.pos), planes(state.vel), self.horizon, cdt)
        if mask is not None:
            # A slot without a neighbour follows the agent's own constant-velocity path
            # FAR away, out of reach of any short-range term that ignores the mask.
            far = (FAR,) + (0.0,) * (len(nbr) - 1)
            nbr = tuple(
                jnp.where(mask[None], q, m[..., None] + f)
                for q, m, f in zip(nbr, mine, far, strict=True)
            )
        ctx = super().context(state)._replace(nbr=nbr, nbr_mask=mask)
        now = (planes(state.pos), planes(gather(state.pos, idx)))
        return ctx._replace(pred_path=self._predator_paths(ctx, now, mine))

    def sensed_centroid(self, ctx: Context, now: tuple[Vec, Vec], mine: Vec) -> Vec:
        """Each agent's estimate of the flock's centroid at the start of every control
        step, ``(T, B, n, 1)`` per component (m).

        The mean of the agent's own constant-velocity path ``mine`` ``(T, B, n)`` and its
        sensed neighbours' predicted paths ``ctx.nbr`` ``(T, B, n, S)`` (masked slots left
        out), step 0 from the positions ``now``: the agents' ``(B, n)`` and the
        neighbours' ``(B, n, S)`` per component.
        """
        own, nbrs = now
        m = 1.0 if ctx.nbr_mask is None else ctx.nbr_mask.astype(own[0].dtype)
        count = 1.0 + jnp.sum(jnp.broadcast_to(m, nbrs[0].shape), axis=-1)  # (B, n)
        out = []
        for o0, q0, o, q in zip(own, nbrs, mine, ctx.nbr, strict=True):
            o = jnp.concatenate([o0[None], o[:-1]])  # (T, B, n): start of each step
            q = jnp.concatenate([q0[None], q[:-1]])  # (T, B, n, S)
            out.append(((o + jnp.sum(m * q, axis=-1)) / count)[..., None])
        return tuple(out)

    def _predator_paths(self, ctx: Context, now: tuple[Vec, Vec], mine: Vec) -> Vec:
        """Each agent's predicted predator positions ``(T, B, n, P)`` per component."""
        pp, pv, pa = ctx.pred
        n = ctx.p0[0].shape[-1]

        def per_agent(q: Array) -> Array:  # (..., B, P) -> (..., B, n, P)
            return jnp.broadcast_to(q[..., None, :], (*q.shape[:-1], n, q.shape[-1]))

        if self.predator_model == "constant_velocity" or pp[0].shape[-1] == 0:
            cv = constant_velocity(pp, pv, self.horizon, self.plant.eta * self.plant.dt)
            return tuple(per_agent(q) for q in cv)
        pred = tuple(tuple(per_agent(q) for q in part) for part in (pp, pv, pa))
        if self.predator_centroid == "flock":
            cent = tuple(
                jnp.broadcast_to(jnp.mean(o, axis=-1, keepdims=True)[..., None], (*o.shape, 1))
                for o in (
                    jnp.concatenate([o0[None], o[:-1]]) for o0, o in zip(now[0], mine, strict=True)
                )
            )
        else:
            cent = self.sensed_centroid(ctx, now, mine)
        return pursuit(pred, cent, self.plant, self.predator_vmax, self.predator_amax)[0]

    def _hand_part(self, term: CostTerm, flock: Planar, w: CostWeights) -> Part | None:
        return term.dmpc(flock, w)

    def _penalty_sum(self, pen: Array) -> Array:
        return pen

    def _reduce_pairs(self, flock: Planar, G: Vec, pair_w: Array | None) -> Vec:
        if pair_w is None:
            return G
        return tuple(g + jnp.sum(pair_w * dk, axis=-1) for g, dk in zip(G, flock.diff, strict=True))

    def _stage_value_and_grad(self, P: Vec, ctx: Context) -> tuple[Array, Vec]:
        """Per-agent sum over the horizon of J^D ``(B, n)`` and its gradient wrt ``P``."""
        diff = tuple(p[..., None] - q for p, q in zip(P, ctx.nbr, strict=True))  # (T, B, n, N)
        flock = Planar(
            "dmpc",
            P,
            diff=diff,
            d2=_dot(diff, diff),
            mask=None if ctx.nbr_mask is None else ctx.nbr_mask[None],
            nearest=self.neighbors if self.cohesion_nearest else 0,
            centred=P,
            nbr=ctx.nbr,
            obstacles=ctx.obstacles,
            target=ctx.target,
            predator=lambda: (ctx.pred_path, None),
        )
        G = tuple(jnp.zeros_like(p) for p in P)
        stage, G = self._sum_terms(flock, 0.0, G)
        return jnp.sum(stage, axis=0), G

    def reference_cost(self, x: Array, state: FlockState, plans: Array | None = None) -> Array:
        """The same objective from the terms' agent restrictions, ``(B, n)``: the test oracle.

        ``x``: ``(T, d, B, n)``; ``plans``: as for :meth:`context`.
        """
        w = self.cost_weights
        ctx = self.context(state, plans)
        acc = jnp.transpose(x, (0, 2, 3, 1))  # (T, B, n, d)
        ps, _ = self.plant.predict(state.pos, state.vel, acc)  # (T, B, n, d)
        nbr = jnp.stack(ctx.nbr, axis=-1)  # (T, B, n, N, d)
        q = jnp.stack(ctx.pred_path, axis=-1)  # (T, B, n, P, d)
        per_step = agent_map(
            lambda p, nb, world: agent_cost(self.terms, p, nb, world, w),
            self.neighbors if self.cohesion_nearest else 0,
        )
        stage = per_step(ps, nbr, q, state.obstacles, state.target, ctx.nbr_mask)  # (T, B, n)
        return jnp.sum(stage, axis=0) + w.lam * jnp.sum(acc * acc, axis=(0, 3))


@register_controller("dmpc")
def make_dmpc(cfg: RunConfig, scenario: Scenario) -> tuple[DMPC, tuple]:
    """DMPC from ``cfg.dmpc`` for ``scenario``.

    ``neighbors`` and ``max_neighbors`` are clamped to n - 1 in flocks of n agents: an
    agent's neighbourhood is at most every other agent, and the objective is a sum
    over whatever neighbours it has.
    """
    m = cfg.dmpc
    n = cfg.scenario.agents
    ctrl = DMPC(
        **controller_fields(m, cfg, scenario, (2, 3)),
        neighbors=min(m.neighbors, n - 1),
        sensing_radius=m.sensing_radius,
        slots=min(m.max_neighbors, n - 1),
        plan_sharing=m.plan_sharing,
        predator_centroid=m.predator_centroid,
        cohesion_nearest=m.cohesion_nearest,
    )
    return ctrl, ()
