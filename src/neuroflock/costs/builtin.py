r"""The paper's cost terms (Eq. 7, 8 and Sec. III-A), registered by name.

=========== =========== ==============================================================
name        kind        stage cost (CMPC) / DMPC restriction to agent i
=========== =========== ==============================================================
cohesion    additive    :math:`J_{cohes} = \frac{2}{n(n-1)} \sum_{i<j} \|p_{ij}\|^2`
                        / :math:`\frac{1}{N} \sum_{j \in N_i} \|p_{ij}\|^2` (Eq. 8)
separation  additive    :math:`\omega \sum_{i<j} s(\|p_{ij}\|)` /
                        :math:`\omega \sum_{j \in N_i} s(\|p_{ij}\|)`
collision   constraint  :math:`c_{ca,ij}^+ = \max(d_{min} - \|p_{ij}\|, 0)`, pairs
                        :math:`i<j` / :math:`(i, j \in N_i)`
obstacle    constraint  :math:`c_{oa,ik}^+ = \max(d_{min} - \mathrm{dist}(p_i, o_k), 0)`
predator    constraint  :math:`c_{p,ik}^+ = \max(d^{pred}_{min} - \|p_i - p^{pred}_k\|, 0)`
target      additive    :math:`\omega_t \frac{1}{n} \sum_i \|p_i - g\|^2` /
                        :math:`\omega_t \|p_i - g\|^2`
=========== =========== ==============================================================

:math:`s` is :func:`neuroflock.costs.terms.separation_pair_term` (cutoff ``w.r``; paper
Eq. 8 has none: ``r = inf``). The paper's objectives are sums of these (Eq. 10):

.. math::
    J_1 &= J_{cohes} + \omega J_{sep} \\
    J_2 &= J_{cohes} + \rho\, P(c_{ca}^+) \\
    J_3 &= J_{cohes} + \omega_t J_{TS} + \rho\, P(c_{ca}^+, c_{oa}^+) \\
    J_4 &= J_{cohes} + \rho\, P(c_{ca}^+, c_p^+)

Each term has its reference value (``jax.numpy`` on natural ``(n, d)`` arrays, the
oracle) and its hand-derived value and gradient in the planar layout (the fast path of
the MPC controllers, :mod:`neuroflock.costs.gradients`). ``hand=False`` builds the same
term without its hand gradient: the controllers then differentiate its reference value
(tests compare the two).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from neuroflock.core import geometry, planar
from neuroflock.core.state import Array
from neuroflock.costs import gradients, terms
from neuroflock.costs.base import CostTerm, CostWeights, Part, Planar, World, register_term

__all__ = ["Cohesion", "Collision", "Obstacle", "Predator", "Separation", "Target"]


@register_term
@dataclass(frozen=True)
class Cohesion(CostTerm):
    """:math:`w_c J_{cohes}` (Eq. 7; DMPC Eq. 8), m^2; ``w.cohesion`` is its weight."""

    name = "cohesion"
    hand: bool = True

    def value(self, pos: Array, world: World, w: CostWeights) -> Array:
        return w.cohesion * terms.cohesion(pos)

    def agent_value(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        d2 = jnp.sum((pos_i - nbr) ** 2, axis=-1)
        # Eq. 8 normalisation 1/|N_i| over the neighbours (or only the nearest ones, see
        # World.nearest); no neighbours means an empty (zero) sum.
        if world.nearest:
            d2 = d2[: world.nearest]
        elif world.nbr_mask is not None:
            m = world.nbr_mask
            return w.cohesion * jnp.sum(jnp.where(m, d2, 0.0)) / jnp.maximum(jnp.sum(m), 1)
        return w.cohesion * jnp.sum(d2, axis=-1) / max(d2.shape[0], 1)

    def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        if not w.cohesion:
            return Part(0.0)
        c = flock.centred
        n = c[0].shape[-1]
        # J_cohes = 2/(n(n-1)) sum_{i<j} |p_ij|^2 = 2/(n-1) sum_i |p_i - mean p|^2.
        k = 2.0 * w.cohesion / (n - 1)
        return Part(k * jnp.sum(planar.dot(c, c), axis=(0, 2)), tuple(2.0 * k * ck for ck in c))

    def pair_cutoff(self, w: CostWeights) -> float | None:
        return 0.0  # O(n) through the centroid: no pair arrays

    def dmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        slots = flock.d2.shape[-1]
        if flock.mask is not None and not flock.nearest:
            m = flock.mask  # (1, B, n, N)
            k = w.cohesion / jnp.maximum(jnp.sum(m, axis=-1), 1)  # (1, B, n)
            wp = jnp.where(m, 2.0 * k[..., None], 0.0) * jnp.ones_like(flock.d2)
            return Part(k * jnp.sum(jnp.where(m, flock.d2, 0.0), axis=-1), None, wp)
        near = min(flock.nearest or slots, slots)
        k = w.cohesion / near
        wp = 2.0 * k * jnp.ones_like(flock.d2)
        if near < slots:
            wp = jnp.where(jnp.arange(slots) < near, wp, 0.0)
        return Part(k * jnp.sum(flock.d2[..., :near], axis=-1), None, wp)


@register_term
@dataclass(frozen=True)
class Separation(CostTerm):
    r""":math:`\omega J_{sep}` over pairs closer than ``w.r`` (Eq. 7), m^2."""

    name = "separation"
    hand: bool = True

    def value(self, pos: Array, world: World, w: CostWeights) -> Array:
        return w.omega * terms.separation(pos, w.r, smooth=w.smooth_cutoff)

    def agent_value(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        d2 = jnp.sum((pos_i - nbr) ** 2, axis=-1)
        sep = terms.separation_pair_term(d2, w.r, smooth=w.smooth_cutoff)
        if world.nbr_mask is not None:
            sep = jnp.where(world.nbr_mask, sep, 0.0)
        return w.omega * jnp.sum(sep, axis=-1)

    def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        sep, pw = gradients.separation(flock.d2, w.omega, w.r, w.smooth_cutoff, flock.mask)
        # Full (n, n) pair matrices or symmetric neighbour lists: each unordered pair
        # appears twice (halve the value).
        return Part(0.5 * jnp.sum(sep, axis=(0, 2, 3)), None, pw)

    def pair_cutoff(self, w: CostWeights) -> float | None:
        # s(d) = 0 for d >= r (both cutoff forms); r = inf keeps CMPC dense.
        return w.r if self.hand else 0.0

    def dmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        sep, wp = gradients.separation(flock.d2, w.omega, w.r, w.smooth_cutoff, flock.mask)
        return Part(jnp.sum(sep, axis=-1), None, wp)


@register_term
@dataclass(frozen=True)
class Collision(CostTerm):
    r"""Inter-agent distances below ``w.dmin``: :math:`c_{ca}^+` (Sec. III-A a), m."""

    name = "collision"
    constraint = True
    hand: bool = True

    def violations(self, pos: Array, world: World, w: CostWeights) -> Array:
        return terms.collision_violation(pos, w.dmin)

    def agent_violations(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        viol = jnp.maximum(w.dmin - terms.safe_norm(pos_i - nbr, axis=-1), 0.0)
        return viol if world.nbr_mask is None else jnp.where(world.nbr_mask, viol, 0.0)

    def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        viol, wv = gradients.violation(flock.d2, w.dmin, flock.mask)
        # Each unordered pair appears twice in the full matrix (or symmetric lists).
        return Part(0.5 * jnp.sum(viol * viol, axis=(-2, -1)), None, wv)

    def pair_cutoff(self, w: CostWeights) -> float | None:
        return w.dmin if self.hand else 0.0  # no violation at d >= dmin

    def dmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        viol, wv = gradients.violation(flock.d2, w.dmin, flock.mask)
        return Part(jnp.sum(viol * viol, axis=-1), None, wv)


@register_term
@dataclass(frozen=True)
class Obstacle(CostTerm):
    r"""Agent-obstacle signed distances below ``w.dmin``: :math:`c_{oa}^+` (2D), m."""

    name = "obstacle"
    constraint = True
    hand: bool = True

    def violations(self, pos: Array, world: World, w: CostWeights) -> Array:
        dist = geometry.signed_distance(pos, world.obstacles, xp=jnp)
        return terms.obstacle_violation(dist, w.dmin)

    def agent_violations(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        return self.violations(pos_i[None], world, w)

    def _hand_part(self, flock: Planar, w: CostWeights, sum_agents: bool) -> Part | None:
        if not self.hand:
            return None
        so, dso = gradients.obstacle_terms(flock.P, flock.obstacles, w.dmin)
        return Part(jnp.sum(so, axis=-1) if sum_agents else so, dso)

    def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        return self._hand_part(flock, w, True)

    def pair_cutoff(self, w: CostWeights) -> float | None:
        return 0.0  # agent-obstacle only

    def dmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        return self._hand_part(flock, w, False)


@register_term
@dataclass(frozen=True)
class Predator(CostTerm):
    r"""Agent-predator distances below ``w.dpred_min``: :math:`c_p^+` (Sec. III-A d), m.

    CMPC's hand gradient goes back through the predator's predicted pursuit of the
    centroid (the flock's pullback); DMPC's agents each predict it from what they sense
    (independent of their plans: no pullback).
    """

    name = "predator"
    constraint = True
    hand: bool = True

    def violations(self, pos: Array, world: World, w: CostWeights) -> Array:
        return terms.predator_violation(pos, world.predator, w.dpred_min)

    def agent_violations(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        # The agent is a flock of one for the shared predator term.
        return self.violations(pos_i[None], world, w)

    def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        Q, q_back = flock.predator()
        sp, dsp, dsq = gradients.predator_terms(flock.P, Q, w.dpred_min)
        back = None
        if q_back is not None:
            back = lambda k: q_back(tuple(k * d for d in dsq))  # noqa: E731
        return Part(jnp.sum(sp, axis=-1), dsp, None, back)

    def pair_cutoff(self, w: CostWeights) -> float | None:
        return 0.0  # agent-predator only

    def dmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        sp, dsp, _ = gradients.predator_terms(flock.P, flock.predator()[0], w.dpred_min)
        return Part(sp, dsp)


@register_term
@dataclass(frozen=True)
class Target(CostTerm):
    r""":math:`\omega_t J_{TS}`, the mean squared distance to the target (Sec. III-A c), m^2."""

    name = "target"
    hand: bool = True

    def value(self, pos: Array, world: World, w: CostWeights) -> Array:
        return w.omega_t * terms.target(pos, world.target)

    def agent_value(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        return w.omega_t * jnp.sum((pos_i - world.target) ** 2, axis=-1)

    def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        n = flock.P[0].shape[-1]
        gd = tuple(p - g[:, None] for p, g in zip(flock.P, flock.target, strict=True))
        val = (w.omega_t / n) * jnp.sum(planar.dot(gd, gd), axis=(0, 2))
        return Part(val, tuple((2.0 * w.omega_t / n) * dk for dk in gd))

    def pair_cutoff(self, w: CostWeights) -> float | None:
        return 0.0  # per agent

    def dmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        if not self.hand:
            return None
        gd = tuple(p - g[:, None] for p, g in zip(flock.P, flock.target, strict=True))
        return Part(w.omega_t * planar.dot(gd, gd), tuple(2.0 * w.omega_t * dk for dk in gd))
