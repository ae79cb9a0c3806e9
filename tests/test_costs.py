"""Tests of neuroflock.costs: the term functions (terms.py) and the paper's objectives
J1..J4 as sums of the registered cost terms (base.py, builtin.py)."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.core.errors import ConfigError
from neuroflock.costs import base as obj
from neuroflock.costs import builtin, terms
from neuroflock.costs.base import CostTerm, World, agent_cost, flock_cost, get_term

KINDS = ("J1", "J2", "J3", "J4")
FORMS = ("exact", "smooth", "eps")

# r = 3 (not the provisional default) so that a small random flock has pairs on both
# sides of the cutoff; the same weights otherwise.
W_TEST = obj.CostWeights(r=3.0)
MARGIN = 0.05  # m: distance kept from every kink (dmin, r, dpred_min) at FD test points


@dataclasses.dataclass(frozen=True)
class GivenObstacleDistances(CostTerm):
    """Test stand-in for the obstacle term: ``world.obstacles`` holds signed distances
    ``(n, M)`` (flock) or ``(M,)`` (agent) directly."""

    name = "given_obstacle_distances"
    constraint = True

    def violations(self, pos: jax.Array, world: World, w: obj.CostWeights) -> jax.Array:
        return terms.obstacle_violation(world.obstacles, w.dmin)

    def agent_violations(self, pos_i, nbr, world: World, w: obj.CostWeights) -> jax.Array:
        return jnp.maximum(w.dmin - world.obstacles, 0.0)


# The paper's objectives (Eq. 10) as sums of terms.
KIND_TERMS = {
    "J1": (builtin.Cohesion(), builtin.Separation()),
    "J2": (builtin.Cohesion(), builtin.Collision()),
    "J3": (builtin.Cohesion(), builtin.Target(), builtin.Collision(), GivenObstacleDistances()),
    "J4": (builtin.Cohesion(), builtin.Collision(), builtin.Predator()),
}


def _batched(f: Callable, args: tuple, ndims: tuple[int, ...]) -> jax.Array:
    """``f`` of one configuration, vmapped over the leading axes of ``args[0]``."""
    if args[0].ndim == ndims[0]:
        return f(*args)
    axes = tuple(0 if a.ndim > nd else None for a, nd in zip(args, ndims, strict=True))
    return jax.vmap(lambda *a: _batched(f, a, ndims), in_axes=axes)(*args)


def stage_cost(kind, pos, w, *, obs_dist=None, pred_pos=None, target=None) -> jax.Array:
    """J_kind of configurations ``pos (..., n, d)`` from :func:`flock_cost`."""
    pos = jnp.asarray(pos)
    n, d = pos.shape[-2:]
    obs = jnp.zeros((n, 0)) if obs_dist is None else jnp.asarray(obs_dist)
    pred = jnp.zeros((0, d)) if pred_pos is None else jnp.asarray(pred_pos)
    g = jnp.zeros(d) if target is None else jnp.asarray(target)
    ts = KIND_TERMS[kind]
    return _batched(
        lambda p, o, q, t: flock_cost(ts, p, World(o, q, t), w), (pos, obs, pred, g), (2, 2, 2, 1)
    )


def agent_stage_cost(
    kind, pos_i, nbr, w, *, obs_dist_i=None, pred_pos=None, target=None
) -> jax.Array:
    """J^D_kind of agent i from :func:`agent_cost`."""
    pos_i, nbr = jnp.asarray(pos_i), jnp.asarray(nbr)
    d = pos_i.shape[-1]
    obs = jnp.zeros(0) if obs_dist_i is None else jnp.asarray(obs_dist_i)
    pred = jnp.zeros((0, d)) if pred_pos is None else jnp.asarray(pred_pos)
    g = jnp.zeros(d) if target is None else jnp.asarray(target)
    ts = KIND_TERMS[kind]
    return _batched(
        lambda p, nb, o, q, t: agent_cost(ts, p, nb, World(o, q, t), w),
        (pos_i, nbr, obs, pred, g),
        (1, 2, 1, 2, 1),
    )


# --------------------------------------------------------------------------- helpers


def fd_check(f: Callable[[jax.Array], jax.Array], x: np.ndarray, h: float = 1e-6) -> None:
    """Compare jax.grad(f) with central finite differences (float64, x64 must be on)."""
    x = np.asarray(x, dtype=np.float64)
    assert jnp.asarray(x).dtype == jnp.float64, "x64 is off"
    basis = np.eye(x.size).reshape((x.size, *x.shape))

    @jax.jit  # one compile per case: the gradient and all 2 * x.size evaluations together
    def both(x: jax.Array) -> tuple[jax.Array, jax.Array]:
        fv = jax.vmap(f)
        fd = (fv(x + h * basis) - fv(x - h * basis)) / (2 * h)
        return jax.grad(f)(x), fd.reshape(x.shape)

    g, fd = (np.asarray(a) for a in both(x))
    assert np.all(np.isfinite(g))
    scale = float(np.max(np.abs(fd)))
    assert scale > 0.0, "degenerate test point: zero gradient"
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * scale)


# Jitted entry points shared by the tests, so each (kind, weights, shape) compiles once
# instead of dispatching op by op.
STAGE = jax.jit(stage_cost, static_argnums=(0, 2))
AGENT = jax.jit(agent_stage_cost, static_argnums=(0, 3))


def disc_dist(pos: jax.Array, centres: jax.Array, radii: jax.Array) -> jax.Array:
    """Signed distance (..., n, M) of points to discs; test stand-in for the obstacle module."""
    return jnp.linalg.norm(pos[..., :, None, :] - centres, axis=-1) - radii


def _clear(d: np.ndarray, kinks: tuple[float, ...]) -> bool:
    return all(np.all(np.abs(d - k) > MARGIN) for k in kinks)


def sample_point(seed: int = 0, n: int = 5, dim: int = 2):
    """A generic configuration for FD tests: every kink avoided, every penalty active.

    Returns (pos (n, dim), pred (1, dim), centres (2, 2), radii (2,), goal (dim,)).
    Agent 0 (the DMPC agent) has a neighbour closer than dmin, one between dmin and r,
    an obstacle within dmin and the predator within dpred_min.
    """
    w = W_TEST
    rng = np.random.default_rng(seed)
    for _ in range(10_000):
        pos = rng.uniform(-2.5, 2.5, size=(n, dim))
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)[np.triu_indices(n, 1)]
        d0 = np.linalg.norm(pos[0] - pos[1:], axis=-1)
        u = rng.normal(size=dim)
        pred = (pos[0] + 3.0 * u / np.linalg.norm(u))[None]
        dp = np.linalg.norm(pos - pred, axis=-1)
        radii = np.array([1.0, 1.5])
        u2 = rng.normal(size=2)
        centres = np.stack([pos[0, :2] + 2.0 * u2 / np.linalg.norm(u2), [6.0, 6.0]])
        do = np.linalg.norm(pos[:, None, :2] - centres, axis=-1) - radii
        if (
            d.min() > 0.5
            and _clear(d, (w.dmin, w.r))
            and d0.min() < w.dmin
            and np.any((d0 > w.dmin) & (d0 < w.r))
            and _clear(dp, (w.dpred_min,))
            and _clear(do, (w.dmin,))
            and do.min() > 0.3
        ):
            goal = rng.uniform(5.0, 8.0, size=dim)
            return pos, pred, centres, radii, goal
    raise AssertionError("no generic sample found")


# --------------------------------------------------------------------------- cohesion


@pytest.mark.parametrize(("n", "dim"), [(2, 2), (3, 3), (7, 2), (30, 2)])
def test_cohesion_centroid_identity_matches_pairwise(n: int, dim: int) -> None:
    pos = np.random.default_rng(n).normal(scale=5.0, size=(3, n, dim)).astype(np.float32)
    fast = np.asarray(terms.cohesion(pos))
    ref = np.asarray(terms.cohesion_pairwise(pos))
    assert fast.shape == (3,)
    np.testing.assert_allclose(fast, ref, rtol=1e-5)
    # The reference itself against a plain double loop.
    loop = [
        2.0 / (n * (n - 1)) * sum(np.sum((p[i] - p[j]) ** 2) for i in range(n) for j in range(i))
        for p in pos.astype(np.float64)
    ]
    np.testing.assert_allclose(ref, loop, rtol=1e-5)


def test_cohesion_single_agent_is_zero() -> None:
    assert float(terms.cohesion(jnp.ones((1, 2)))) == 0.0
    assert float(terms.cohesion_pairwise(jnp.ones((1, 2)))) == 0.0


# --------------------------------------------------------------------------- FD gradients


def _term_cases() -> dict[str, tuple[Callable, np.ndarray]]:
    pos, pred, centres, radii, goal = sample_point(1)
    n = pos.shape[0]
    rng = np.random.default_rng(7)
    c_pairs = jnp.asarray(rng.uniform(0.5, 1.5, n * (n - 1) // 2))
    c_n = jnp.asarray(rng.uniform(0.5, 1.5, n * 2))
    obs_dist = np.linalg.norm(pos[:, None, :] - centres, axis=-1) - radii
    w = W_TEST
    x_pp = np.concatenate([pos, pred])  # agents then predator
    x_pg = np.concatenate([pos, goal[None]])
    viol = np.array([0.3, 0.0, 1.2, 0.7, 0.0])

    def pen(form: str) -> Callable:
        return lambda v: terms.penalty([v[:3], v[3:]], form)

    return {
        "cohesion": (terms.cohesion, pos),
        "cohesion_pairwise": (terms.cohesion_pairwise, pos),
        "separation_smooth": (lambda p: terms.separation(p, w.r, smooth=True), pos),
        "separation_hard": (lambda p: terms.separation(p, w.r, smooth=False), pos),
        "collision_violation": (lambda p: c_pairs @ terms.collision_violation(p, w.dmin), pos),
        "obstacle_violation": (lambda o: c_n @ terms.obstacle_violation(o, w.dmin), obs_dist),
        "predator_violation": (
            lambda x: c_n[:n] @ terms.predator_violation(x[:n], x[n:], w.dpred_min),
            x_pp,
        ),
        "target": (lambda x: terms.target(x[:n], x[n]), x_pg),
        "penalty_exact": (pen("exact"), viol),
        "penalty_smooth": (pen("smooth"), viol),
        "penalty_eps": (pen("eps"), viol),
        "control_effort": (terms.control_effort, rng.normal(size=(3, n, 2))),
        "safe_norm": (lambda x: jnp.sum(terms.safe_norm(x)), rng.normal(size=(4, 3))),
    }


TERM_NAMES = (
    "cohesion",
    "cohesion_pairwise",
    "separation_smooth",
    "separation_hard",
    "collision_violation",
    "obstacle_violation",
    "predator_violation",
    "target",
    "penalty_exact",
    "penalty_smooth",
    "penalty_eps",
    "control_effort",
    "safe_norm",
)


@pytest.mark.parametrize("name", TERM_NAMES)
def test_term_gradient_matches_finite_differences(name: str) -> None:
    with jax.enable_x64(True):
        f, x = _term_cases()[name]
        fd_check(f, x)


def _weights(form: str, smooth: bool) -> obj.CostWeights:
    return dataclasses.replace(W_TEST, penalty_form=form, smooth_cutoff=smooth)


# J1 has no penalty: its variants are the two cutoffs; J2 takes every penalty form, J3 and
# J4 the two that differ most (each form is also checked alone as a term).
OBJ_CASES = [
    ("J1", "smooth", True),
    ("J1", "smooth", False),
    *[("J2", f, True) for f in FORMS],
    *[(k, f, True) for k, f in itertools.product(("J3", "J4"), ("exact", "smooth"))],
]


@pytest.mark.parametrize(("kind", "form", "smooth"), OBJ_CASES)
def test_stage_cost_gradient_matches_finite_differences(kind: str, form: str, smooth: bool) -> None:
    with jax.enable_x64(True):
        pos, pred, centres, radii, goal = sample_point(2)
        w = _weights(form, smooth)
        c, rr, g, pp = (jnp.asarray(a) for a in (centres, radii, goal, pred))

        def f(p: jax.Array) -> jax.Array:
            return stage_cost(kind, p, w, obs_dist=disc_dist(p, c, rr), pred_pos=pp, target=g)

        fd_check(f, pos)
        if kind != "J1":  # the penalty is really active at this point
            assert float(terms.penalty([terms.collision_violation(pos, w.dmin)], "smooth")) > 0


@pytest.mark.parametrize(("kind", "form", "smooth"), OBJ_CASES)
def test_agent_stage_cost_gradient_matches_finite_differences(
    kind: str, form: str, smooth: bool
) -> None:
    with jax.enable_x64(True):
        pos, pred, centres, radii, goal = sample_point(3)
        w = _weights(form, smooth)
        c, rr, g = (jnp.asarray(a) for a in (centres, radii, goal))
        n = pos.shape[0]
        x = np.concatenate([pos, pred])  # agent 0, its 4 neighbours, the predator

        def f(x: jax.Array) -> jax.Array:
            return agent_stage_cost(
                kind,
                x[0],
                x[1:n],
                w,
                obs_dist_i=disc_dist(x[0][None], c, rr)[0],
                pred_pos=x[n:],
                target=g,
            )

        fd_check(f, x)


# --------------------------------------------------------------------------- non-smooth points


def test_exact_penalty_gradient_is_zero_at_zero_violation() -> None:
    v = jnp.zeros(6)
    for form in FORMS:
        val, g = jax.jit(jax.value_and_grad(lambda v, f=form: terms.penalty([v, v[:2]], f)))(v)
        assert float(val) == 0.0
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_array_equal(np.asarray(g), 0.0)
    # J2 far from any violation: only cohesion pulls (no NaN leaks from sqrt(0)).
    pos = jnp.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    w = obj.CostWeights(penalty_form="exact")
    g_j2, g_coh = jax.jit(
        lambda p: (jax.grad(lambda p: stage_cost("J2", p, w))(p), jax.grad(terms.cohesion)(p))
    )(pos)
    np.testing.assert_allclose(np.asarray(g_j2), np.asarray(g_coh), rtol=1e-6)


def test_exact_penalty_is_two_norm_of_concatenation() -> None:
    a, b = jnp.array([0.3, 0.0, 1.2]), jnp.array([[0.5, 0.4]])
    got = terms.penalty([a[None], b], "exact")
    np.testing.assert_allclose(np.asarray(got), [np.sqrt(0.09 + 1.44 + 0.25 + 0.16)], rtol=1e-6)
    eps = terms.PENALTY_EPS
    s = 0.09 + 1.44 + 0.25 + 0.16
    np.testing.assert_allclose(
        float(terms.penalty([a[None], b], "eps")[0]), np.sqrt(s + eps**2) - eps, rtol=1e-6
    )
    np.testing.assert_allclose(float(terms.penalty([a[None], b], "smooth")[0]), s, rtol=1e-6)


def _coincident() -> jax.Array:
    pos = np.random.default_rng(4).uniform(-3, 3, size=(5, 2)).astype(np.float32)
    pos[1] = pos[0]
    return jnp.asarray(pos)


def _variants(kind: str) -> list[obj.CostWeights]:
    """J1 varies the cutoff; J2 every penalty form; J3, J4 the exact one (sqrt at 0)."""
    if kind == "J1":
        return [obj.CostWeights(smooth_cutoff=s) for s in (True, False)]
    forms = FORMS if kind == "J2" else ("exact",)
    return [obj.CostWeights(penalty_form=f) for f in forms]


@pytest.mark.parametrize("kind", KINDS)
def test_coincident_agents_give_finite_values_and_gradients(kind: str) -> None:
    pos = _coincident()
    pred = pos[:1]  # the predator on top of agent 0 as well
    obs = jnp.full((5, 3), 1e6).at[0, 0].set(0.0)  # padding rows + one agent on a boundary
    goal = pos[0]
    for w in _variants(kind):

        @jax.jit
        def both(p: jax.Array, w: obj.CostWeights = w) -> tuple:
            def f(p: jax.Array) -> jax.Array:
                return stage_cost(kind, p, w, obs_dist=obs, pred_pos=pred, target=goal)

            def fa(p: jax.Array) -> jax.Array:
                return agent_stage_cost(
                    kind, p[0], p[1:], w, obs_dist_i=obs[0], pred_pos=pred, target=goal
                )

            return jax.value_and_grad(f)(p), jax.value_and_grad(fa)(p)

        for val, g in both(pos):
            assert np.isfinite(float(val)), (kind, w)
            assert np.all(np.isfinite(np.asarray(g))), (kind, w)


def test_coincident_separation_is_huge_but_finite() -> None:
    pos = _coincident()

    @jax.jit
    def run(p: jax.Array) -> tuple:
        sep = [
            jax.value_and_grad(lambda p, s=s: terms.separation(p, 6.0, smooth=s))(p)
            for s in (True, False)
        ]
        pen = jax.grad(lambda p: terms.penalty([terms.collision_violation(p, 2.0)], "exact"))
        return sep, terms.collision_violation(p, 2.0), pen(p)

    sep, v, g_pen = run(pos)
    for val, g in sep:
        assert 0.5 / terms.D2_FLOOR < float(val) < np.inf
        assert np.all(np.isfinite(np.asarray(g)))
    assert float(v[0]) == pytest.approx(2.0)  # pair (0, 1) comes first
    assert np.all(np.isfinite(np.asarray(g_pen)))


def test_obstacle_padding_gives_zero_violation_and_gradient() -> None:
    obs = jnp.full((4, 3), 1e6, dtype=jnp.float32)
    v, vjp = jax.vjp(lambda o: terms.obstacle_violation(o, 2.0), obs)
    assert v.shape == (12,)
    np.testing.assert_array_equal(np.asarray(v), 0.0)
    np.testing.assert_array_equal(np.asarray(vjp(jnp.ones(12))[0]), 0.0)


# --------------------------------------------------------------------------- behaviour


@pytest.mark.parametrize("form", FORMS)
def test_gradient_descent_on_j2_separates_a_close_pair(form: str) -> None:
    w = obj.CostWeights(penalty_form=form)
    pos = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.5, 8.0]])
    grad = jax.jit(jax.grad(lambda p: stage_cost("J2", p, w)))
    dist = [1.0]
    for _ in range(3):
        pos = pos - 1e-6 * grad(pos)  # 1/rho-scaled step: stable for every form
        dist.append(float(jnp.linalg.norm(pos[0] - pos[1])))
    assert all(b > a for a, b in itertools.pairwise(dist)), dist
    assert dist[-1] < w.dmin + 0.5  # pushed apart, not thrown away


def test_smooth_separation_is_continuous_at_r_and_hard_one_jumps() -> None:
    r = 6.0

    def sep(dist: float, smooth: bool) -> float:
        pos = jnp.array([[0.0, 0.0], [dist, 0.0]])
        return float(terms.separation(pos, r, smooth=smooth))

    below, above = r * (1 - 1e-4), r * (1 + 1e-4)
    assert sep(above, True) == 0.0 and sep(above, False) == 0.0
    assert 0.0 < sep(below, True) < 1e-3 / r**2
    assert sep(below, False) == pytest.approx(1.0 / r**2, rel=1e-3)
    # Same pair term in the agent (DMPC) restriction (cohesion part removed).
    for smooth, jump in ((True, 0.0), (False, 1.0 / r**2)):
        w = obj.CostWeights(r=r, omega=1e4, smooth_cutoff=smooth)
        near = float(AGENT("J1", jnp.zeros(2), jnp.array([[below, 0.0]]), w)) - below**2
        far = float(AGENT("J1", jnp.zeros(2), jnp.array([[above, 0.0]]), w)) - above**2
        assert far == pytest.approx(0.0, abs=1e-4)
        assert near == pytest.approx(1e4 * jump, abs=1e-3 * 1e4 / r**2)


def test_agent_j1_with_infinite_r_is_paper_eq8() -> None:
    w = obj.CostWeights(r=float("inf"), smooth_cutoff=True, omega=30.0)
    pi = jnp.array([1.0, 2.0])
    nb = jnp.array([[4.0, 6.0], [1.0, 12.0], [-20.0, 2.0]])
    d2 = np.sum((np.asarray(nb) - np.asarray(pi)) ** 2, axis=-1)
    expected = d2.mean() + 30.0 * np.sum(1.0 / d2)
    assert float(agent_stage_cost("J1", pi, nb, w)) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_translation_invariance_of_j1_j2(dim: int) -> None:
    rng = np.random.default_rng(dim)
    pos = jnp.asarray(rng.uniform(-4, 4, size=(6, dim)), dtype=jnp.float32)
    shift = jnp.asarray(rng.uniform(-20, 20, size=dim), dtype=jnp.float32)
    for kind in ("J1", "J2"):
        a = STAGE(kind, pos, W_TEST)
        b = STAGE(kind, pos + shift, W_TEST)
        assert float(a) > 0.0
        np.testing.assert_allclose(float(a), float(b), rtol=1e-4)
        a = AGENT(kind, pos[0], pos[1:], W_TEST)
        b = AGENT(kind, pos[0] + shift, pos[1:] + shift, W_TEST)
        np.testing.assert_allclose(float(a), float(b), rtol=1e-4)
    for f in (terms.cohesion, lambda p: terms.separation(p, 3.0)):
        f = jax.jit(f)
        np.testing.assert_allclose(float(f(pos)), float(f(pos + shift)), rtol=1e-4)


# --------------------------------------------------------------------------- shapes, batching


def test_violation_shapes_and_batching() -> None:
    rng = np.random.default_rng(5)
    b, n, m, p = 3, 6, 4, 2
    pos = jnp.asarray(rng.uniform(-3, 3, size=(b, n, 2)), dtype=jnp.float32)
    pred = jnp.asarray(rng.uniform(-3, 3, size=(b, p, 2)), dtype=jnp.float32)
    obs = jnp.asarray(rng.uniform(-1, 5, size=(b, n, m)), dtype=jnp.float32)
    assert terms.collision_violation(pos, 2.0).shape == (b, n * (n - 1) // 2)
    assert terms.obstacle_violation(obs, 2.0).shape == (b, n * m)
    assert terms.predator_violation(pos, pred, 4.0).shape == (b, n * p)
    goal = jnp.array([7.0, 7.0])
    w = obj.CostWeights(penalty_form="exact")
    kw = {"obs_dist": obs, "pred_pos": pred, "target": jnp.broadcast_to(goal, (b, 2))}
    for kind in ("J1", "J3", "J4"):  # separation, obstacles + target, predator
        batched = STAGE(kind, pos, w, **kw)
        assert batched.shape == (b,)
        single = [
            STAGE(kind, pos[k], w, obs_dist=obs[k], pred_pos=pred[k], target=goal) for k in range(b)
        ]
        np.testing.assert_allclose(np.asarray(batched), np.asarray(single), rtol=1e-5)


def test_j3_penalty_combines_ca_and_oa_as_one_norm() -> None:
    pos = jnp.array([[0.0, 0.0], [1.5, 0.0], [9.0, 9.0]])
    obs = jnp.array([[0.5, 1e6], [3.0, 1e6], [3.0, 1e6]])
    goal = jnp.zeros(2)
    w = obj.CostWeights(penalty_form="exact", rho=1.0, omega_t=0.0)
    got = stage_cost("J3", pos, w, obs_dist=obs, target=goal)
    ca, oa = 0.5, 1.5  # pair (0,1) violates by 0.5, agent 0 / obstacle 0 by 1.5
    expected = float(terms.cohesion(pos)) + np.hypot(ca, oa)
    assert float(got) == pytest.approx(expected, rel=1e-6)


def test_default_weights_come_from_the_configs() -> None:
    from neuroflock.core.config import MPCConfig, ScenarioConfig

    w, m, sc = obj.CostWeights(), MPCConfig(), ScenarioConfig()
    fields = ("omega", "r", "smooth_cutoff", "rho", "penalty_form", "omega_t", "lam")
    assert all(getattr(w, f) == getattr(m, f) for f in fields)
    assert (w.omega, w.r, w.penalty_form) == (2000.0, 3.75, "exact")
    assert (w.dmin, w.dpred_min) == (sc.dmin, sc.dpred_min) == (2.0, 4.0)
    # DMPC: 150 over the sensed neighbourhood (the paper's 30 packs it; docs/mpc.md).
    assert obj.OMEGA_DMPC == 150.0
    hash(w)  # usable as a static jit argument


# --------------------------------------------------------------------------- errors


def test_unknown_term_and_form_raise() -> None:
    with pytest.raises(ConfigError, match=r"unknown cost term 'J5'.*cohesion.*separation"):
        get_term("J5")
    with pytest.raises(ValueError, match="unknown penalty form"):
        obj.CostWeights(penalty_form="squared")
    with pytest.raises(ValueError, match="unknown penalty form"):
        terms.penalty([jnp.ones(2)], "squared")
    assert get_term("collision").constraint and not get_term("cohesion").constraint
