r"""Cost terms as units: the objective of a scenario is the sum of its named terms.

A scenario lists term names (``Scenario.terms``); :func:`get_term` resolves each to a
:class:`CostTerm`. Two kinds of term exist:

- **additive** terms (cohesion, separation, target, most user terms) contribute their
  value :math:`J_k(p)` directly;
- **constraint** terms (collision, obstacle, predator; ``constraint = True``) return a
  violation vector :math:`c_k^+(p)`; all of them are penalised *together*,
  :math:`\rho\, P(\sum_k \|c_k^+\|^2)` with the penalty form ``w.penalty_form``
  (:func:`neuroflock.costs.terms.penalty`: the exact form is the paper's
  :math:`\sqrt{J_{CA}^2 + J_{OA}^2}`).

The stage cost of one configuration is therefore

.. math::
    J(p) = \sum_{k \in \text{additive}} J_k(p)
         + \rho\, P\Big(\sum_{k \in \text{constraint}} \|c_k^+(p)\|^2\Big),

which gives the paper's objectives (Eq. 10) from the built-in terms
(:mod:`neuroflock.costs.builtin`): J1 = cohesion + separation, J2 = cohesion +
collision, J3 = cohesion + collision + obstacle + target, J4 = cohesion + collision +
predator.

What a term implements (the rest has defaults):

- ``value(pos, world, w)`` (additive) or ``violations(pos, world, w)`` (constraint): the
  *reference* value at one configuration, ``pos (n, d)``, written with ``jax.numpy``
  and differentiable with ``jax.grad``; ``world`` is a :class:`World` (obstacles,
  predator positions, target), ``w`` the :class:`CostWeights`.
- ``agent_value`` / ``agent_violations``: DMPC's restriction to agent i (paper Eq. 6/8:
  agent i's own position, its N nearest neighbours predicted at constant velocity). The
  default evaluates the flock-level value on the local flock :math:`\{i\} \cup N(i)`
  (agent i first); only agent i's plan is a decision variable, so only its position is
  differentiated.
- ``cmpc(flock, w)`` / ``dmpc(flock, w)``: optional hand-derived value and gradient in
  the planar layout (a :class:`Part`); ``None`` (the default) makes the controllers
  differentiate the reference value with ``jax.vjp`` instead (:func:`fallback_cmpc`,
  :func:`fallback_dmpc`), so a user term needs no calculus at all.
- ``pair_cutoff(w)``: for CMPC's neighbour lists in large flocks
  (:mod:`neuroflock.costs.pairs`), the distance beyond which the term's pair part in
  ``cmpc`` vanishes; the default keeps CMPC on dense pair arrays for a term with its
  own ``cmpc`` (and allows the lists for one without).

Terms are frozen dataclasses (hashable: they are static ``jit`` arguments inside the
controllers).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from neuroflock.core.config import PENALTY_FORMS, MPCConfig, RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.planar import Vec, add, planes
from neuroflock.core.state import Array
from neuroflock.costs import terms

__all__ = [
    "OMEGA_CMPC",
    "OMEGA_DMPC",
    "CostTerm",
    "CostWeights",
    "Part",
    "Planar",
    "World",
    "agent_cost",
    "fallback_cmpc",
    "fallback_dmpc",
    "flock_cost",
    "get_term",
    "register_term",
    "resolve_terms",
    "term_names",
]

# The defaults below come from the configs, the one source of defaults.
_CMPC = MPCConfig()
_SCENARIO = ScenarioConfig()

#: Separation weight of the centralized basic-flocking cost (authors' ``ws``).
OMEGA_CMPC: float = _CMPC.omega
#: Separation weight of the distributed basic-flocking cost over the sensed neighbourhood
#: (SPEC section 3; the paper's 30 packs it below dmin, docs/mpc.md).
OMEGA_DMPC: float = RunConfig().dmpc.omega


@dataclasses.dataclass(frozen=True)
class CostWeights:
    r"""Weights and radii of the objectives (hashable: usable as a static jit argument).

    Open choices (the paper is silent or its literal form misbehaves; SPEC sections 3,
    7, 8; values calibrated in closed loop, ``docs/mpc.md``): ``r`` (the authors' rs =
    10 spread their CMPC flock to D = 49 against Table I's 22.0), ``smooth_cutoff``
    (the hard cutoff makes the cost jump at r and parks pairs there), ``penalty_form``
    (exact gave the fewest collisions with the Adam solver), ``lam`` = 1 and
    ``omega_t`` = 10 (the authors' values). Separation sums run over unordered pairs
    (:math:`i<j`); the paper's ordered :math:`E(p)` differs by a factor 2 absorbed by
    omega.

    Attributes:
        omega: separation weight :math:`\omega`, m^4 (so that :math:`\omega J_{sep}` is
            in m^2 like the cohesion term); DMPC uses :data:`OMEGA_DMPC`.
        r: separation cutoff radius, m (``inf``: paper Eq. 8's uncut sum).
        smooth_cutoff: use :math:`1/d^2 - 1/r^2` (continuous at r) instead of the
            paper's hard cutoff.
        rho: penalty weight :math:`\rho` of the constraint terms.
        penalty_form: one of ``PENALTY_FORMS`` ("exact", "smooth", "eps").
        omega_t: target-seeking weight :math:`\omega_t`.
        lam: control-effort weight :math:`\lambda` (paper Eq. 5, 6).
        dmin: minimum agent-agent and agent-obstacle distance, m.
        dpred_min: minimum agent-predator distance, m.
        cohesion: weight of :math:`J_{cohes}` (1 in every paper objective; 0 makes CMPC
            separable, which a test uses).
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
    cohesion: float = 1.0

    def __post_init__(self) -> None:
        # Only the string is checked: numeric fields may legitimately be traced values.
        if self.penalty_form not in PENALTY_FORMS:
            raise ValueError(
                f"unknown penalty form {self.penalty_form!r}; "
                f"valid forms: {', '.join(PENALTY_FORMS)}"
            )


class World(NamedTuple):
    """What a reference value sees besides the agents, at one configuration.

    ``obstacles``: ``(M, 6)`` rows (2D; M may be 0); ``predator``: predicted predator
    positions ``(P, d)`` (P = 0 or 1), m; ``target``: ``(d,)``, m. ``nbr_mask``: DMPC
    only, ``(N,)`` bool, which rows of the neighbour array are agent i's neighbours
    (None: all). DMPC keeps a fixed number of neighbour slots; a slot outside the
    sensing neighbourhood holds a point :data:`FAR` away from agent i, so a term that
    ignores the mask still sees no short-range interaction with it (a term over all
    neighbours, like cohesion, must honour the mask).
    """

    obstacles: Array
    predator: Array
    target: Array
    nbr_mask: Array | None = None
    nearest: int = 0
    """DMPC: the first ``nearest`` neighbour rows are the agent's nearest neighbours
    (always inside the mask), the ones cohesion averages over (0: every neighbour)."""


FAR = 1.0e4
"""Distance (m) at which DMPC parks a neighbour slot that holds no neighbour."""


class Part(NamedTuple):
    """A term's hand-derived contribution in the planar layout.

    ``value``: additive terms CMPC ``(B,)`` (summed over the horizon), DMPC
    ``(T, B, n)``; constraint terms the summed squared violations, CMPC ``(T, B)``, DMPC
    ``(T, B, n)``. ``grad``: d value / d P, ``(T, B, n)`` per component (None: zero).
    ``pair_w``: a pair weight matrix ``w`` with d value / d diff_ij = w_ij diff_ij, CMPC
    ``(T, B, n, n)`` over the centred positions (``(T, B, n, K)`` over the neighbour-list
    slots when ``Planar.pairs`` is set), DMPC ``(T, B, n, N)`` to the neighbours (None:
    no pair part); the controller reduces all terms' weights once.
    ``back``: constraint terms only: given the penalty factor ``k`` (``(T, B, 1)``,
    rho times the penalty's slope), the gradient on P through the predicted predator.
    """

    value: Any
    grad: Vec | None = None
    pair_w: Array | None = None
    back: Callable[[Array], Vec] | None = None


class Planar:
    """The predicted flock a hand gradient sees, in the planar layout (one control step).

    Attributes:
      layout: ``"cmpc"`` or ``"dmpc"``.
      P: predicted positions ``(T, B, n)`` per component, m.
      diff, d2: CMPC: centred pair differences ``(T, B, n, n)`` per component, or
        ``(T, B, n, K)`` to the neighbour-list slots when ``pairs`` is set; DMPC:
        differences to the neighbours ``(T, B, n, N)``; and their squared norms.
      mask: CMPC's off-diagonal ``(n, n)`` mask, or ``(1, B, n, K)`` (which list slots
        hold a candidate); DMPC: ``(1, B, n, N)``, which neighbour slots hold neighbours
        (None: all of them).
      pairs: CMPC's neighbour lists ``(B, n, K)`` (agent indices; None: the dense
        ``(n, n)`` layout). The lists are symmetric and hold every pair that can come
        within :meth:`CostTerm.pair_cutoff` over the horizon
        (:mod:`neuroflock.costs.pairs`), so a pair term written over the full matrix
        (each unordered pair twice, masked) reads the same over the slots.
      nearest: DMPC: the first ``nearest`` slots hold the nearest neighbours, the
        ones cohesion averages over (0: all slots).
      centred: CMPC: positions relative to the centroid, per component (DMPC: P).
      nbr: DMPC: neighbours predicted at constant velocity ``(T, B, n, N)`` per
        component (CMPC: ``()``).
      obstacles: ``(B, M, 6)``; target: ``(B,)`` per component.
    """

    def __init__(
        self,
        layout: str,
        P: Vec,
        *,
        diff: Vec,
        d2: Array,
        mask: Array | None,
        nearest: int = 0,
        centred: Vec,
        nbr: Vec,
        obstacles: Array,
        target: Vec,
        predator: Callable[[], tuple[Vec, Callable[[Vec], Vec] | None]],
        pairs: Array | None = None,
    ) -> None:
        self.layout = layout
        self.P, self.diff, self.d2, self.mask, self.nearest = P, diff, d2, mask, nearest
        self.pairs = pairs
        self.centred, self.nbr = centred, nbr
        self.obstacles, self.target = obstacles, target
        self._predict = predator
        self._predator: tuple | None = None

    def predator(self) -> tuple[Vec, Callable[[Vec], Vec] | None]:
        """Predicted predator positions per component and their pullback.

        CMPC: ``(T, B, P)``, one prediction per flock; DMPC: ``(T, B, n, P)``, each
        agent's own (from what it senses), with no pullback.

        The pullback maps d cost / d Q onto d cost / d P (None when the prediction does
        not depend on the agents). Computed on first use, once per objective evaluation.
        """
        if self._predator is None:
            self._predator = self._predict()
        return self._predator


class CostTerm:
    """Base of the cost terms (see the module docstring). Subclass as a frozen dataclass.

    Class attributes: ``name`` (the registry key), ``constraint`` (penalised jointly
    with the other constraint terms instead of added).
    """

    name: ClassVar[str] = ""
    constraint: ClassVar[bool] = False

    def value(self, pos: Array, world: World, w: CostWeights) -> Array:
        """Additive term: its value ``()`` at positions ``pos (n, d)``."""
        raise NotImplementedError(f"cost term {self.name!r} defines no value")

    def violations(self, pos: Array, world: World, w: CostWeights) -> Array:
        """Constraint term: its violation vector ``(m,)`` (length) at ``pos (n, d)``."""
        raise NotImplementedError(f"cost term {self.name!r} defines no violations")

    def agent_value(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        """DMPC: agent i's value ``()`` from ``pos_i (d,)`` and neighbours ``nbr (N, d)``.

        Default: the flock-level value of the local flock {i} U N(i).
        """
        return self.value(jnp.concatenate([pos_i[None], nbr]), world, w)

    def agent_violations(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        """DMPC: agent i's violations ``(m,)``; default: those of the local flock."""
        return self.violations(jnp.concatenate([pos_i[None], nbr]), world, w)

    def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        """Hand-derived CMPC contribution, or None to differentiate the reference value."""
        return None

    def pair_cutoff(self, w: CostWeights) -> float | None:
        """CMPC neighbour lists: the distance (m) at and beyond which the term's pair part
        in :meth:`cmpc` is zero (0: it has none), or None when :meth:`cmpc` needs the
        dense ``(n, n)`` pair arrays.

        Default: 0 for a term without a hand CMPC path (its reference value is
        differentiated, which never reads the pair arrays), None for one with its own
        :meth:`cmpc` (it may read ``Planar.diff`` in any way), which keeps CMPC dense.
        """
        return 0.0 if type(self).cmpc is CostTerm.cmpc else None

    def dmpc(self, flock: Planar, w: CostWeights) -> Part | None:
        """Hand-derived DMPC contribution, or None to differentiate the reference value."""
        return None

    def scalar(self, pos: Array, world: World, w: CostWeights) -> Array:
        """The flock-level contribution before the penalty: value or summed squared violation."""
        if self.constraint:
            return jnp.sum(jnp.square(self.violations(pos, world, w)))
        return self.value(pos, world, w)

    def agent_scalar(self, pos_i: Array, nbr: Array, world: World, w: CostWeights) -> Array:
        """DMPC's counterpart of :meth:`scalar`."""
        if self.constraint:
            return jnp.sum(jnp.square(self.agent_violations(pos_i, nbr, world, w)))
        return self.agent_value(pos_i, nbr, world, w)


_TERMS: dict[str, CostTerm] = {}


def register_term(term: Any) -> Any:
    """Register a cost term under its ``name``; usable as a class decorator.

    Accepts an instance or a class (registered as its default instance, the class is
    returned). Registering an equal term again is a no-op; a different term under a
    taken name is a ValueError.
    """
    inst = term() if isinstance(term, type) else term
    if not isinstance(inst, CostTerm) or not inst.name:
        raise ValueError(f"{term!r} is not a named CostTerm")
    old = _TERMS.get(inst.name)
    if old is not None and old != inst:
        raise ValueError(f"cost term {inst.name!r} registered twice")
    hash(inst)  # a static jit argument inside the controllers: must be hashable
    _TERMS[inst.name] = inst
    return term


def get_term(name: str) -> CostTerm:
    """The registered term ``name``; ConfigError listing the known ones otherwise."""
    try:
        return _TERMS[name]
    except KeyError:
        raise ConfigError(
            f"unknown cost term {name!r} (known: {', '.join(term_names())})"
        ) from None


def term_names() -> list[str]:
    """Names of the registered cost terms, sorted."""
    return sorted(_TERMS)


def resolve_terms(names: Sequence[str]) -> tuple[CostTerm, ...]:
    """The terms of ``names``, in order (ConfigError for an unknown one)."""
    return tuple(get_term(n) for n in names)


def _penalised(values: list[Array], violations: list[Array], w: CostWeights) -> Array:
    total = sum(values) if values else 0.0
    if violations:
        total = total + w.rho * terms.penalty_slope(sum(violations), w.penalty_form)[0]
    return total


def flock_cost(ts: Sequence[CostTerm], pos: Array, world: World, w: CostWeights) -> Array:
    r"""Reference stage cost :math:`J(p)` of one configuration ``pos (n, d)``: ``()``.

    The additive terms' values plus :math:`\rho P(\sum_k \|c_k^+\|^2)` over the
    constraint terms (module docstring). Differentiable with ``jax.grad``.
    """
    add_ = [t.scalar(pos, world, w) for t in ts if not t.constraint]
    con = [t.scalar(pos, world, w) for t in ts if t.constraint]
    return _penalised(add_, con, w)


def agent_cost(
    ts: Sequence[CostTerm], pos_i: Array, nbr: Array, world: World, w: CostWeights
) -> Array:
    r"""Reference DMPC stage cost :math:`J^D_i` of agent i: ``()``.

    ``pos_i (d,)``, neighbours ``nbr (N, d)``; the same combination as
    :func:`flock_cost` over the terms' agent restrictions.
    """
    add_ = [t.agent_scalar(pos_i, nbr, world, w) for t in ts if not t.constraint]
    con = [t.agent_scalar(pos_i, nbr, world, w) for t in ts if t.constraint]
    return _penalised(add_, con, w)


def agent_map(fn: Callable[[Array, Array, World], Array], nearest: int = 0) -> Callable[..., Array]:
    """``fn(pos_i, nbr, world)`` over every control step, flock and agent.

    The result takes positions ``(T, B, n, d)``, neighbours ``(T, B, n, N, d)``, the
    predator as each agent predicts it ``(T, B, n, P, d)``, obstacles ``(B, M, 6)``,
    target ``(B, d)`` and the
    neighbour mask ``(B, n, N)`` (or None) and returns ``(T, B, n)``; ``nearest`` as
    in :class:`World`.
    """

    def one(p: Array, nb: Array, qq: Array, o: Array, g: Array, m: Array | None) -> Array:
        return fn(p, nb, World(o, qq, g, m, nearest))

    per_agent = jax.vmap(one, in_axes=(0, 0, 0, None, None, 0))
    per_flock = jax.vmap(per_agent)
    return jax.vmap(per_flock, in_axes=(0, 0, 0, None, None, None))


def _stack(v: Vec) -> Array:
    return jnp.stack(v, axis=-1)


def fallback_cmpc(term: CostTerm, flock: Planar, w: CostWeights) -> Part:
    """CMPC contribution of ``term`` from ``jax.vjp`` of its reference value.

    Each configuration ``(t, b)`` is evaluated with :meth:`CostTerm.scalar`; the
    cotangent on the predicted predator is pulled back onto the agents through the
    prediction (immediately for an additive term, after the penalty factor for a
    constraint term).
    """
    pos = _stack(flock.P)  # (T, B, n, d)
    Q, q_back = flock.predator()
    q = _stack(Q)  # (T, B, P, d)
    obstacles, target = flock.obstacles, _stack(flock.target)

    def one(p: Array, qq: Array, o: Array, g: Array) -> Array:
        return term.scalar(p, World(o, qq, g), w)

    per_step = jax.vmap(jax.vmap(one), in_axes=(0, 0, None, None))  # (T, B)
    val, pull = jax.vjp(lambda p, qq: per_step(p, qq, obstacles, target), pos, q)
    gp, gq = pull(jnp.ones_like(val))
    grad, gQ = planes(gp), planes(gq)
    if term.constraint:
        back = None
        if q_back is not None:
            back = lambda k: q_back(tuple(k * g for g in gQ))  # noqa: E731
        return Part(val, grad, None, back)
    if q_back is not None:
        grad = add(grad, q_back(gQ))
    return Part(jnp.sum(val, axis=0), grad)


def fallback_dmpc(term: CostTerm, flock: Planar, w: CostWeights) -> Part:
    """DMPC contribution of ``term`` from ``jax.vjp`` of its agent restriction.

    Each agent ``(t, b, i)`` is evaluated with :meth:`CostTerm.agent_scalar`; only the
    agent's own position is differentiated (neighbours and predator are predicted
    independently of its plan).
    """
    pos = _stack(flock.P)  # (T, B, n, d)
    nbr = _stack(flock.nbr)  # (T, B, n, N, d)
    q = _stack(flock.predator()[0])  # (T, B, n, P, d)
    obstacles, target = flock.obstacles, _stack(flock.target)
    per_step = agent_map(lambda p, nb, world: term.agent_scalar(p, nb, world, w), flock.nearest)
    mask = None if flock.mask is None else flock.mask[0]
    val, pull = jax.vjp(lambda p: per_step(p, nbr, q, obstacles, target, mask), pos)
    return Part(val, planes(pull(jnp.ones_like(val))[0]))
