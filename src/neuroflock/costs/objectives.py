r"""Flocking objectives J1..J4 (paper Eq. 10) and their DMPC restrictions to one agent.

Stage costs are evaluated at one predicted configuration; the MPC objective of paper
Eq. 5 / 6 is their sum over the horizon plus :math:`\lambda` times the control effort
(:func:`horizon_cost`, :func:`agent_horizon_cost`).

=====  ==========================================================================
kind   stage cost (centralized, CMPC)
=====  ==========================================================================
J1     :math:`J_{cohes} + \omega J_{sep}` (basic flocking, Eq. 10a)
J2     :math:`J_{cohes} + \rho\,P(c_{ca}^+)` (collision avoidance, Eq. 10b)
J3     :math:`J_{cohes} + \omega_t J_{TS} + \rho\,P(c_{ca}^+, c_{oa}^+)` (obstacles +
       target, Eq. 10c)
J4     :math:`J_{cohes} + \rho\,P(c_{ca}^+, c_p^+)` (predator avoidance, Eq. 10d)
=====  ==========================================================================

:math:`P` is :func:`neuroflock.costs.terms.penalty`; with form ``"exact"`` it is the
2-norm of all violations together, i.e. the paper's :math:`J_{CA}` and
:math:`\sqrt{J_{CA}^2 + J_{OA}^2}`.

Open choices (the paper is silent or its literal form misbehaves; SPEC sections 3, 7, 8)
------------------------------------------------------------------------------------------
- ``r`` (separation cutoff radius): the paper gives no value; the authors' code used
  ``rs`` = 10 (``rc`` = 8.4), and with omega = 2000 their CMPC spread the flock to a
  diameter of about 49 against the paper's Table I CMPC diameter of 22.0 (n = 30).
  Neighbours settle near ``r``. :class:`CostWeights` takes its defaults from
  :class:`neuroflock.core.config.MPCConfig` (r = 3.75, calibrated in closed loop on
  calibration seeds: ``docs/mpc.md``).
- ``smooth_cutoff`` = True: the separation term is
  :math:`\max(1/d^2 - 1/r^2, 0)` instead of the paper's hard cutoff :math:`1/d^2`,
  :math:`d<r`. The hard cutoff makes the cost jump at ``r``; the optimiser then parks
  pairs exactly at ``r``. The smooth form removes the jump and changes nothing else
  qualitatively. ``smooth_cutoff=False`` gives the paper's form.
- ``penalty_form``: the paper's exact penalty (``"exact"``) has a gradient of
  :math:`\rho` times a unit vector as soon as any pair is too close and 0 otherwise;
  with a fixed-step gradient MPC the prototype chattered and broke dmin (closest pair
  1.44 for dmin = 2). ``"smooth"`` is the squared violation, ``"eps"`` the
  epsilon-smoothed norm. With the MPC's scale-free Adam solver the exact form gave the
  fewest collisions in closed loop and is the default
  (:class:`neuroflock.core.config.MPCConfig`, ``docs/mpc.md``).
- ``lam`` (:math:`\lambda`, control-effort weight) = 1.0: not in the paper; the
  authors' effective value (their code divides both the state cost and the action cost
  by T, so their ratio is 1).
- ``omega_t`` (:math:`\omega_t`, target weight) = 10.0: not in the paper; the
  authors' value (``wt`` in their ``gmpc.conf``).
- ``omega`` = 2000 for CMPC (authors' ``ws``); DMPC uses 30 (:data:`OMEGA_DMPC`, set it
  with ``dataclasses.replace(w, omega=OMEGA_DMPC)``). ``rho`` = 1e5, ``dmin`` = 2 m,
  ``dpred_min`` = 4 m as in SPEC sections 2-3.
- Separation sums run over unordered pairs (:math:`i<j`) as in the authors' code; the
  paper's set :math:`E(p)` in Eq. 7 is written with ordered pairs (a factor 2 absorbed
  by omega).

DMPC restriction (:func:`agent_stage_cost`): the paper defines only Eq. 8; for every
kind the agent cost is that kind's J restricted to agent i: cohesion over its N
neighbours with Eq. 8's :math:`1/N` normalisation, separation over
:math:`j \in N_i` (same pair term and cutoff as J1; ``r = inf`` gives Eq. 8 literally),
penalties over the pairs :math:`(i, j \in N_i)`, :math:`(i, \text{obstacles})`,
:math:`(i, \text{predator})`, and the target term :math:`\|p_i - g\|^2`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from neuroflock.core.config import MPCConfig, RunConfig, ScenarioConfig
from neuroflock.costs import terms

__all__ = [
    "KINDS",
    "OMEGA_CMPC",
    "OMEGA_DMPC",
    "CostWeights",
    "agent_horizon_cost",
    "agent_stage_cost",
    "horizon_cost",
    "stage_cost",
]

Kind = Literal["J1", "J2", "J3", "J4"]

#: Valid objective kinds.
KINDS: tuple[str, ...] = ("J1", "J2", "J3", "J4")

# The defaults below come from the configs, the one source of defaults.
_CMPC = MPCConfig()
_SCENARIO = ScenarioConfig()

#: Separation weight of the centralized basic-flocking cost (authors' ``ws``).
OMEGA_CMPC: float = _CMPC.omega
#: Separation weight of the distributed basic-flocking cost (SPEC section 3).
OMEGA_DMPC: float = RunConfig().dmpc.omega


@dataclasses.dataclass(frozen=True)
class CostWeights:
    r"""Weights and radii of the objectives (hashable: usable as a static jit argument).

    Attributes:
        omega: separation weight :math:`\omega` (J1), m^4 (so that :math:`\omega J_{sep}`
            is in m^2 like the cohesion term).
        r: separation cutoff radius, m (default: CMPC's calibrated ``MPCConfig.r``).
        smooth_cutoff: use :math:`1/d^2 - 1/r^2` (continuous at r) instead of the
            paper's hard cutoff.
        rho: penalty weight :math:`\rho` (J2-J4).
        penalty_form: one of ``terms.PENALTY_FORMS`` ("exact", "smooth", "eps").
        omega_t: target-seeking weight :math:`\omega_t` (J3).
        lam: control-effort weight :math:`\lambda` (paper Eq. 5, 6).
        dmin: minimum agent-agent and agent-obstacle distance, m.
        dpred_min: minimum agent-predator distance, m.
    """

    omega: float = _CMPC.omega
    r: float = _CMPC.r
    smooth_cutoff: bool = _CMPC.smooth_cutoff
    rho: float = _CMPC.rho
    penalty_form: str = _CMPC.penalty_form
    omega_t: float = _CMPC.omega_t
    lam: float = _CMPC.lam
    dmin: float = _SCENARIO.dmin
    dpred_min: float = _SCENARIO.dpred_min

    def __post_init__(self) -> None:
        # Only the string is checked: numeric fields may legitimately be traced values.
        if self.penalty_form not in terms.PENALTY_FORMS:
            raise ValueError(
                f"unknown penalty form {self.penalty_form!r}; "
                f"valid forms: {', '.join(terms.PENALTY_FORMS)}"
            )


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown objective kind {kind!r}; valid kinds: {', '.join(KINDS)}")


def _require(kind: str, **inputs: object) -> None:
    missing = [name for name, value in inputs.items() if value is None]
    if missing:
        raise ValueError(f"objective {kind} needs {', '.join(missing)}")


def stage_cost(
    kind: Kind | str,
    pos: ArrayLike,
    w: CostWeights,
    *,
    obs_dist: ArrayLike | None = None,
    pred_pos: ArrayLike | None = None,
    target: ArrayLike | None = None,
) -> Array:
    r"""Centralized stage cost :math:`J_k(p)` of paper Eq. 10 at one configuration.

    .. math::
        J_1 &= J_{cohes} + \omega J_{sep} \\
        J_2 &= J_{cohes} + \rho\, P(c_{ca}^+) \\
        J_3 &= J_{cohes} + \omega_t J_{TS} + \rho\, P(c_{ca}^+, c_{oa}^+) \\
        J_4 &= J_{cohes} + \rho\, P(c_{ca}^+, c_p^+)

    with :math:`J_{cohes} = \frac{2}{n(n-1)}\sum_{i<j}\|p_{ij}\|^2`, separation and
    collision pairs unordered (:math:`i<j`), and :math:`P` the penalty of form
    ``w.penalty_form``. Inputs a kind does not use are ignored.

    Args:
        kind: "J1" | "J2" | "J3" | "J4".
        pos: agent positions ``(..., n, d)``, m.
        w: weights.
        obs_dist: signed agent-obstacle distances ``(..., n, M)``, m (J3).
        pred_pos: predator positions ``(..., P, d)``, m (J4).
        target: target position ``(..., d)``, m (J3).
    Returns:
        ``(...)``, cost units (m^2 for the cohesion part).
    Raises:
        ValueError: unknown kind, or a required input is None.
    """
    _check_kind(kind)
    if kind == "J3":
        _require(kind, obs_dist=obs_dist, target=target)
    elif kind == "J4":
        _require(kind, pred_pos=pred_pos)
    pos = jnp.asarray(pos)
    cost = terms.cohesion(pos)
    if kind == "J1":
        return cost + w.omega * terms.separation(pos, w.r, smooth=w.smooth_cutoff)
    viol = [terms.collision_violation(pos, w.dmin)]
    if kind == "J3":
        viol.append(terms.obstacle_violation(obs_dist, w.dmin))
        cost = cost + w.omega_t * terms.target(pos, target)
    elif kind == "J4":
        viol.append(terms.predator_violation(pos, pred_pos, w.dpred_min))
    return cost + w.rho * terms.penalty(viol, w.penalty_form)


def agent_stage_cost(
    kind: Kind | str,
    pos_i: ArrayLike,
    nbr_pos: ArrayLike,
    w: CostWeights,
    *,
    obs_dist_i: ArrayLike | None = None,
    pred_pos: ArrayLike | None = None,
    target: ArrayLike | None = None,
) -> Array:
    r"""DMPC stage cost :math:`J^D_{k,i}` of agent i: kind ``kind`` restricted to i.

    With :math:`N = |N_i|` neighbours and :math:`p_{ij} = p_i - p_j`:

    .. math::
        J^D_{1,i} &= \frac{1}{N}\sum_{j\in N_i}\|p_{ij}\|^2
                    + \omega \sum_{j\in N_i} s(\|p_{ij}\|) \\
        J^D_{2,i} &= \frac{1}{N}\sum_{j\in N_i}\|p_{ij}\|^2 + \rho\, P(c_{ca,i}^+) \\
        J^D_{3,i} &= \ldots + \omega_t \|p_i - g\|^2 + \rho\, P(c_{ca,i}^+, c_{oa,i}^+) \\
        J^D_{4,i} &= \ldots + \rho\, P(c_{ca,i}^+, c_{p,i}^+)

    where :math:`s` is :func:`terms.separation_pair_term` (cutoff ``w.r``; paper Eq. 8
    has no cutoff: pass ``r = inf``), :math:`c_{ca,ij}^+ = \max(d_{min} - \|p_{ij}\|,
    0)` over :math:`j \in N_i`, :math:`c_{oa,ik}^+ = \max(d_{min} - \mathrm{dist}_{ik},
    0)`, :math:`c_{p,ik}^+ = \max(d^{pred}_{min} - \|p_i - p^{pred}_k\|, 0)`.
    Inputs a kind does not use are ignored.

    Args:
        kind: "J1" | "J2" | "J3" | "J4".
        pos_i: position of agent i ``(..., d)``, m.
        nbr_pos: positions of its N neighbours ``(..., N, d)``, m.
        w: weights (use ``omega = OMEGA_DMPC`` for the paper's DMPC).
        obs_dist_i: signed distances of agent i to the obstacles ``(..., M)``, m (J3).
        pred_pos: predator positions ``(..., P, d)``, m (J4).
        target: target position ``(..., d)``, m (J3).
    Returns:
        ``(...)``, cost units.
    Raises:
        ValueError: unknown kind, or a required input is None.
    """
    _check_kind(kind)
    if kind == "J3":
        _require(kind, obs_dist_i=obs_dist_i, target=target)
    elif kind == "J4":
        _require(kind, pred_pos=pred_pos)
    pos_i = jnp.asarray(pos_i)
    nbr_pos = jnp.asarray(nbr_pos)
    diff = pos_i[..., None, :] - nbr_pos
    d2 = jnp.sum(diff * diff, axis=-1)
    n_nbr = nbr_pos.shape[-2]
    # Eq. 8 normalisation 1/|N_i|; no neighbours means an empty (zero) sum.
    cost = jnp.sum(d2, axis=-1) / max(n_nbr, 1)
    if kind == "J1":
        sep = terms.separation_pair_term(d2, w.r, smooth=w.smooth_cutoff)
        return cost + w.omega * jnp.sum(sep, axis=-1)
    viol = [jnp.maximum(w.dmin - terms.safe_norm(diff, axis=-1), 0.0)]
    if kind == "J3":
        viol.append(jnp.maximum(w.dmin - jnp.asarray(obs_dist_i), 0.0))
        gdiff = pos_i - jnp.asarray(target)
        cost = cost + w.omega_t * jnp.sum(gdiff * gdiff, axis=-1)
    elif kind == "J4":
        # The agent is a flock of one for the shared predator term.
        viol.append(terms.predator_violation(pos_i[..., None, :], pred_pos, w.dpred_min))
    return cost + w.rho * terms.penalty(viol, w.penalty_form)


def horizon_cost(
    kind: Kind | str,
    pos_traj: ArrayLike,
    acc: ArrayLike,
    w: CostWeights,
    *,
    obs_dist: ArrayLike | None = None,
    pred_pos: ArrayLike | None = None,
    target: ArrayLike | None = None,
) -> Array:
    r"""CMPC objective of paper Eq. 5 over a predicted horizon.

    .. math::
        \sum_{t=1}^{T} J_k(p(k+t \mid k)) + \lambda \sum_{t=0}^{T-1} \sum_i
        \|a_i(k+t \mid k)\|^2

    Args:
        kind: "J1" | "J2" | "J3" | "J4".
        pos_traj: predicted positions ``(..., T, n, d)`` at control steps k+1..k+T, m.
        acc: the acceleration sequence ``(..., T, n, d)``, m/s^2.
        w: weights.
        obs_dist: ``(..., T, n, M)``, m, per predicted step (J3).
        pred_pos: predicted predator positions ``(..., T, P, d)``, m (J4).
        target: fixed target ``(..., d)``, m (J3).
    Returns:
        ``(...)``, cost units.
    """
    if target is not None:
        target = jnp.asarray(target)[..., None, :]  # broadcast over the T axis
    stage = stage_cost(kind, pos_traj, w, obs_dist=obs_dist, pred_pos=pred_pos, target=target)
    return jnp.sum(stage, axis=-1) + w.lam * terms.control_effort(acc)


def agent_horizon_cost(
    kind: Kind | str,
    pos_i_traj: ArrayLike,
    nbr_traj: ArrayLike,
    acc_i: ArrayLike,
    w: CostWeights,
    *,
    obs_dist_i: ArrayLike | None = None,
    pred_pos: ArrayLike | None = None,
    target: ArrayLike | None = None,
) -> Array:
    r"""DMPC objective of paper Eq. 6 for agent i over a predicted horizon.

    .. math::
        \sum_{t=1}^{T} J^D_{k,i}(p(k+t \mid k)) + \lambda \sum_{t=0}^{T-1}
        \|a_i(k+t \mid k)\|^2

    Neighbours are predicted by the caller (the paper: zero acceleration).

    Args:
        kind: "J1" | "J2" | "J3" | "J4".
        pos_i_traj: predicted positions of agent i ``(..., T, d)``, m.
        nbr_traj: predicted neighbour positions ``(..., T, N, d)``, m.
        acc_i: agent i's acceleration sequence ``(..., T, d)``, m/s^2.
        w: weights.
        obs_dist_i: ``(..., T, M)``, m (J3).
        pred_pos: ``(..., T, P, d)``, m (J4).
        target: fixed target ``(..., d)``, m (J3).
    Returns:
        ``(...)``, cost units.
    """
    if target is not None:
        target = jnp.asarray(target)[..., None, :]
    stage = agent_stage_cost(
        kind, pos_i_traj, nbr_traj, w, obs_dist_i=obs_dist_i, pred_pos=pred_pos, target=target
    )
    acc_i = jnp.asarray(acc_i)
    return jnp.sum(stage, axis=-1) + w.lam * terms.control_effort(acc_i[..., None, :])
