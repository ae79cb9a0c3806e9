"""The safety filter (controllers/safety/, docs/safety.md): its braking law, its
barrier's invariance under braking, its QP against an exact solver, its config
checks, its counts in the metrics, and the property test: from random filter-safe
states, random, adversarial and junk nominal accelerations never bring a pair
closer than dmin nor an agent within dmin of an obstacle, in 2D and 3D, with and
without obstacles and the predator, over 300 control steps of the point-mass plant."""

from __future__ import annotations

import re
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from neuroflock import RunConfig, ScenarioConfig, simulate
from neuroflock.controllers import make_controller, safety
from neuroflock.controllers.safety import (
    COUNT_KEYS,
    CBFFilter,
    braking_acc,
    braking_distance,
    filter_accelerations,
)
from neuroflock.controllers.safety.fused import check_nominals, solve_agents
from neuroflock.core.config import SafetyConfig, override, validate
from neuroflock.core.errors import ConfigError
from neuroflock.core.geometry import signed_distance
from neuroflock.core.state import FlockState, bound_norm
from neuroflock.plants.point_mass import PointMass, point_mass_substeps
from neuroflock.scenarios import initial_state, scenario_of
from neuroflock.simulation import Dynamics, world_step
from neuroflock.spatial.neighbors import gather, knn
from safety_reference import agent_filter, barrier_values, dual_qp, exact_qp_2d

N_AGENTS = 6
STEPS = 300
DMIN = 2.0
MODES = ("random", "centroid", "nearest", "junk")
"""Nominal accelerations of the property test."""
WORLDS = {
    "2d": (2, 0, False),
    "3d": (3, 0, False),
    "obstacles": (2, 3, False),
    "predator": (2, 0, True),
}
"""(dimension, obstacles, predator) of each world the tests fly."""


def make_filter(dim: int, obstacles: bool = False, predator: bool = False) -> CBFFilter:
    return CBFFilter(
        dim=dim,
        dt=0.1,
        eta=3,
        vmax=2.0,
        amax=1.5,
        dmin=DMIN,
        dpred_min=4.0,
        margin=0.05,
        gamma=1.0,
        neighbors=12,
        iterations=30,
        obstacles=obstacles,
        predator=predator,
        pred_vmax=2.5,
        pred_amax=1.875,
        pred_headway=3.0,
        pred_gamma=0.3,
    )


def flock(pos, vel, obstacles=None, pred=None) -> FlockState:
    pos = jnp.asarray(pos, jnp.float32)
    b, _, d = pos.shape
    pp = jnp.zeros((b, 0, d)) if pred is None else jnp.asarray(pred, jnp.float32)
    obs = jnp.zeros((b, 0, 6)) if obstacles is None else jnp.asarray(obstacles, jnp.float32)
    return FlockState(
        pos,
        jnp.asarray(vel, jnp.float32),
        pp,
        jnp.zeros_like(pp),
        jnp.zeros_like(pp),
        obs,
        jnp.zeros((b, d)),
    )


# --- the braking law and its segment -------------------------------------------------


def test_braking_distance_is_exact_for_the_discrete_plant():
    f = make_filter(2)
    speeds = np.linspace(0.0, 2.0, 23)
    vel = jnp.asarray(np.stack([speeds, np.zeros_like(speeds)], -1)[None], jnp.float32)
    pos = jnp.zeros_like(vel)
    for _ in range(12):  # 12 control steps stop any speed up to vmax
        pos, vel, _, _ = point_mass_substeps(
            pos, vel, braking_acc(vel, f), dt=f.dt, eta=f.eta, vmax=f.vmax, amax=f.amax
        )
    assert np.allclose(np.asarray(vel), 0.0, atol=1e-6)
    travelled = np.asarray(pos[0, :, 0])
    assert np.allclose(travelled, braking_distance(speeds, f, np), atol=1e-5)
    assert np.allclose(np.asarray(pos[0, :, 1]), 0.0)  # a straight segment
    # Continuous at the step boundaries (multiples of T amax) and increasing.
    fine = braking_distance(np.linspace(0, 2, 2001), f, np)
    assert np.all(np.diff(fine) >= 0) and np.max(np.diff(fine)) < 2e-3


@pytest.fixture(scope="module")
def brake_and_barrier():
    f = make_filter(2, obstacles=True)
    dyn = Dynamics(PointMass(), 2.5, 1.875, False)

    @jax.jit
    def run(state):
        h0 = barrier_values(f, state)
        new, _ = world_step(dyn, state, braking_acc(state.vel, f))
        return h0, barrier_values(f, new)

    return run


def test_braking_never_decreases_any_barrier(brake_and_barrier):
    rng = np.random.default_rng(3)
    for _ in range(5):
        pos = rng.uniform(-6, 6, (2, 10, 2))
        vel = rng.uniform(-1.4, 1.4, (2, 10, 2))
        obs = np.array([[[0, 1.0, 2.0, 1.5, 0, 0], [1, -3.0, 0.0, 1.0, 2.0, 0.4]]] * 2)
        (hp0, ho0), (hp1, ho1) = brake_and_barrier(flock(pos, vel, obs))
        off = ~np.eye(10, dtype=bool)
        assert np.all(np.asarray(hp1)[:, off] >= np.asarray(hp0)[:, off] - 1e-4)
        assert np.all(np.asarray(ho1) >= np.asarray(ho0) - 1e-4)


# --- the per-agent solve --------------------------------------------------------------


def test_dual_qp_close_to_an_exact_solver():
    rng = np.random.default_rng(0)
    qp = jax.jit(partial(dual_qp, amax=1.5), static_argnames="iterations")
    errs = {30: [], 300: []}
    for _ in range(60):
        m = int(rng.integers(1, 8))
        G = rng.normal(size=(m, 2)) * rng.uniform(0.05, 1.0, (m, 1))
        feasible = rng.uniform(-1, 1, 2)
        b = G @ feasible + rng.uniform(0.0, 0.3, m)  # the set holds a point
        a0 = rng.uniform(-3, 3, 2)
        exact = exact_qp_2d(a0, G, b, 1.5)
        for it in errs:
            a = np.asarray(qp(jnp.asarray(a0), jnp.asarray(G), jnp.asarray(b), iterations=it))
            errs[it].append(np.linalg.norm(a - exact))
    # Many iterations converge; 30 (the default) come close, and the exact check after
    # the solve (not this accuracy) carries the guarantee.
    assert np.median(errs[300]) < 1e-3
    assert np.median(errs[30]) < 0.05


def test_a_safe_nominal_passes_unchanged():
    f = make_filter(2)
    state = flock([[[0.0, 0.0], [20.0, 0.0], [0.0, 20.0]]], [[[0.5, 0.0], [0.0, 0.5], [0, 0]]])
    acc = jnp.asarray([[[1.0, 0.2], [-0.3, 0.4], [0.0, -1.5]]])
    out, counts = jax.jit(partial(filter_accelerations, f))(state, acc)
    assert np.array_equal(np.asarray(out), np.asarray(acc))
    assert float(counts[0, 1]) == 0  # no agent modified


@pytest.fixture(scope="module")
def checks():
    """Per world: the fused check of every nominal (``check_nominals``) and the per-agent
    reference (``agent_filter(..., check_only=True)``), jitted, on 8 kNN slots."""
    k = 8

    def reference(f, state, acc):
        idx = knn(state.pos, k)
        npos, nvel = gather(state.pos, idx), gather(state.vel, idx)
        nmask = jnp.sqrt(jnp.sum((state.pos[:, :, None] - npos) ** 2, -1)) <= f.sensing_radius
        one = partial(agent_filter, f, check_only=True)
        per = jax.vmap(jax.vmap(one, in_axes=(0,) * 6 + (None,) * 3))
        return per(
            state.pos,
            state.vel,
            acc,
            npos,
            nvel,
            nmask,
            state.obstacles,
            state.pred_pos,
            state.pred_vel,
        )[1]

    def fused(f, state, acc):
        return check_nominals(f, state, bound_norm(acc, f.amax), knn(state.pos, k), k)[0]

    out = {}
    for name, (dim, n_obs, predator) in WORLDS.items():
        f = make_filter(dim, n_obs > 0, predator)
        out[name] = (jax.jit(partial(reference, f)), jax.jit(partial(fused, f)))
    return out


def _crowd(rng, spread: float, dim: int, n_obs: int):
    """4 flocks of 16 agents in a box of half side ``spread``: positions, speeds up to 2,
    nominal accelerations of three scales up to junk 1e6, and (``n_obs``) a circle and
    two rectangles per flock, or None."""
    pos = rng.uniform(-spread, spread, (4, 16, dim))
    dirs = rng.normal(size=(4, 16, dim))
    vel = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True) * rng.uniform(0, 2, (4, 16, 1))
    acc = rng.normal(size=(4, 16, dim)) * rng.choice([0.3, 1.5, 1e6], (4, 16, 1))
    obs = None
    if n_obs:
        circles = [[0, *rng.uniform(-spread, spread, 2), rng.uniform(0.5, 3), 0, 0]]
        rects = [[1, *rng.uniform(-spread, spread, 2), *rng.uniform(0.5, 3, 2), 1.0]] * 2
        obs = np.array([circles + rects] * 4)
    return pos, vel, acc, obs


@pytest.mark.parametrize("world", list(WORLDS))
def test_fused_check_agrees_with_the_per_agent_check(checks, world):
    """The check every agent's nominal gets (one fused pass over the flock) says what the
    per-agent check says, agent by agent: it decides who skips the solve, so a wrong
    'pass' would let an unsafe nominal through."""
    dim, n_obs, predator = WORLDS[world]
    reference, fused = checks[world]
    rng = np.random.default_rng(7)
    passed = failed = 0
    for spread in (6.0, 12.0, 30.0):  # crowded to sparse: both outcomes occur
        pos, vel, acc, obs = _crowd(rng, spread, dim, n_obs)
        pred = rng.uniform(-spread, spread, (4, 1, dim)) if predator else None
        state = flock(pos, vel, obs, pred)
        if predator:
            state = state.replace(pred_vel=jnp.asarray(rng.normal(size=(4, 1, dim)), jnp.float32))
        acc = jnp.asarray(acc, jnp.float32)
        want, got = np.asarray(reference(state, acc)), np.asarray(fused(state, acc))
        np.testing.assert_array_equal(got, want)
        passed, failed = passed + want.sum(), failed + (~want).sum()
    assert passed > 20 and failed > 20


@pytest.mark.slow  # 20 s a world, mostly compiling the per-agent reference solve
@pytest.mark.parametrize("world", ["3d", "obstacles"])
def test_fused_solve_is_safe_and_agrees_with_the_per_agent_solve(world):
    """The solve of the agents whose nominal fails (on components, every agent at once)
    returns accelerations that pass the per-agent exact check, and mostly the same as
    the per-agent solve: the dual QP stops after 30 iterations, where round-off can
    tip it (or the check at its tolerance) to another candidate (docs/safety.md)."""
    dim, n_obs, predator = WORLDS[world]
    f = make_filter(dim, n_obs > 0, predator)
    k = 8

    def reference(state, acc):
        idx = knn(state.pos, k)
        npos, nvel = gather(state.pos, idx), gather(state.vel, idx)
        nmask = jnp.sqrt(jnp.sum((state.pos[:, :, None] - npos) ** 2, -1)) <= f.sensing_radius
        args = (state.obstacles, state.pred_pos, state.pred_vel)
        per = jax.vmap(jax.vmap(partial(agent_filter, f), in_axes=(0,) * 6 + (None,) * 3))
        want, _ = per(state.pos, state.vel, acc, npos, nvel, nmask, *args)
        rows = jnp.broadcast_to(jnp.arange(state.agents), state.pos.shape[:2])
        got, _ = solve_agents(f, state, rows, idx, acc)
        check = jax.vmap(
            jax.vmap(partial(agent_filter, f, check_only=True), in_axes=(0,) * 6 + (None,) * 3)
        )
        return want, got, check(state.pos, state.vel, got, npos, nvel, nmask, *args)[1]

    reference = jax.jit(reference)
    rng = np.random.default_rng(11)
    close = total = 0
    for spread in (6.0, 12.0):
        pos, vel, acc, obs = _crowd(rng, spread, dim, n_obs)
        want, got, safe = (
            np.asarray(x) for x in reference(flock(pos, vel, obs), jnp.asarray(acc, jnp.float32))
        )
        assert safe.all()
        close += (np.abs(want - got).max(-1) < 1e-3).sum()
        total += safe.size
    assert close >= 0.9 * total


def test_filtered_dnc_shares_its_knn():
    """A DNC behind the filter reads the filter's kNN (one of max(N, K + 1) slots)
    instead of its own: the DNC's accelerations are the same bits, and the filtered
    step holds one kNN, not two."""
    cfg = RunConfig(
        scenario=ScenarioConfig(name="collision", agents=30),
        controller="dnc",
        model="collision-dnn",
        safety=SafetyConfig(filter="cbf"),
    )
    ctrl, params = make_controller(cfg, scenario_of(cfg))
    state = initial_state(cfg)
    carry = ctrl.init(params, state)
    dnc = ctrl.inner
    assert dnc.knn_slots == 5 < ctrl.filt.neighbors + 1

    @jax.jit
    def both(params, state):
        own, _ = dnc.step(params, state, carry[0])
        shared, _ = dnc.step(params, state, carry[0], idx=knn(state.pos, 13))
        return own, shared

    own, shared = both(params, state)
    np.testing.assert_array_equal(np.asarray(shared), np.asarray(own))
    jaxpr = str(jax.make_jaxpr(ctrl.step)(params, state, carry))
    assert jaxpr.count("top_k[") == 1


# --- config and wiring ----------------------------------------------------------------


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("safety.filter", "shield", "safety.filter must be one of none, cbf"),
        ("safety.margin", "0", "safety.margin must be positive"),
        ("safety.gamma", "0", "safety.gamma must be in (0, 1]"),
        ("safety.gamma", "1.5", "safety.gamma must be in (0, 1]"),
        ("safety.predator_gamma", "-1", "safety.predator_gamma must be in (0, 1]"),
        ("safety.neighbors", "-1", "safety.neighbors must be in [0, 64] (0: by dimension)"),
        ("safety.neighbors", "65", "safety.neighbors must be in [0, 64] (0: by dimension)"),
        ("safety.iterations", "0", "safety.iterations in [1, 10000]"),
        ("safety.iterations", "100000", "safety.iterations in [1, 10000]"),
        ("safety.predator_headway", "-0.5", "safety.predator_headway must be in [0, 1e+06]"),
        ("safety.margin", "1e7", "safety.margin must be positive and at most 1e+06"),
        ("safety.margin", "nan", "safety.margin must be a finite number"),
    ],
)
def test_bad_safety_config_is_one_line_error(key, value, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        validate(override(RunConfig(), {key: value}))


@pytest.mark.parametrize(
    "scen, given, slots", [("basic", 0, 12), ("basic3d", 0, 24), ("basic3d", 6, 6)]
)
def test_default_slots_follow_the_dimension(scen, given, slots):
    """safety.neighbors = 0 (the default) gives 12 slots in 2D and 24 in 3D; a value wins."""
    cfg = RunConfig(
        scenario=ScenarioConfig(name=scen),
        safety=SafetyConfig(filter="cbf", neighbors=given),
    )
    assert safety.make_filter(cfg, scenario_of(cfg)).neighbors == slots


def test_filtered_run_reports_its_counts():
    cfg = RunConfig(
        scenario=ScenarioConfig(name="collision", agents=8),
        controller="reynolds",
        runs=2,
        time=6.0,
        seed=0,
        safety=SafetyConfig(filter="cbf"),
    )
    s = simulate(cfg).summary()
    assert s["safety_agent_steps"] == 2 * 8 * cfg.control_steps
    for key in ("modified_steps", "mean_delta_acc", "braking_steps", "infeasible_steps"):
        assert key in s
    assert s["ic_count"] == 0 and s["infeasible_steps"] == 0
    assert (
        "modified_steps"
        not in simulate(validate(override(cfg, {"safety.filter": "none"}))).summary()
    )


# --- the property test ----------------------------------------------------------------


def _sample(rng, f, dim, n_obs, predator, barrier):
    """A random filter-safe state (every barrier >= 0), redrawing one agent at a time."""
    side = 10.0
    pos = rng.uniform(-side / 2, side / 2, (1, N_AGENTS, dim))
    dirs = rng.normal(size=(1, N_AGENTS, dim))
    vel = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True) * rng.uniform(0, 2, (1, N_AGENTS, 1))
    rows = []
    for _ in range(n_obs):
        if rng.random() < 0.5:
            rows.append([0, *rng.uniform(-side, side, 2), rng.uniform(0.5, 3.0), 0, 0])
        else:
            rows.append(
                [1, *rng.uniform(-side, side, 2), *rng.uniform(0.5, 3.0, 2), rng.uniform(0, 3)]
            )
    obs = np.array([rows]) if rows else None
    pred = None
    if predator:
        u = rng.normal(size=dim)
        pred = (15.0 * u / np.linalg.norm(u))[None, None]
    for _ in range(20000):
        state = flock(pos, vel, obs, pred)
        hp, ho = (np.asarray(h[0]) for h in barrier(state))
        bad = [i for i in range(N_AGENTS) if (hp[i, :i] < 0).any() or (ho[i] < 0).any()]
        if not bad:
            return state
        i = bad[0]
        pos[0, i] = rng.uniform(-side / 2, side / 2, dim)
        vel[0, i] = rng.normal(size=dim)
        vel[0, i] *= rng.uniform(0, 2) / np.linalg.norm(vel[0, i])
    raise AssertionError("no filter-safe state found")


@pytest.fixture(scope="module")
def worlds():
    """Per world: its filter, a jitted barrier and a jitted 300-step closed loop."""
    out = {}
    for name, (dim, n_obs, predator) in WORLDS.items():
        f = make_filter(dim, n_obs > 0, predator)
        dyn = Dynamics(PointMass(dim=dim), 2.5, 1.875, predator)

        def nominal(s, key, mode):
            def toward(t):
                d = t - s.pos
                return 1.5 * d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-6)

            d2 = jnp.sum((s.pos[:, :, None] - s.pos[:, None]) ** 2, -1) + 1e9 * jnp.eye(N_AGENTS)
            nearest = jnp.take_along_axis(s.pos, jnp.argmin(d2, -1)[..., None], axis=1)
            rnd = jax.random.uniform(key, s.pos.shape, minval=-1.0, maxval=1.0)
            return jax.lax.switch(
                mode,
                [
                    lambda: 1.5 * rnd,
                    lambda: toward(jnp.mean(s.pos, axis=1, keepdims=True)),
                    lambda: toward(nearest),
                    lambda: 1e6 * rnd,
                ],
            )

        @partial(jax.jit, static_argnums=(0, 1, 2))
        def loop(f, dyn, n_obs, state, key, mode):
            def body(carry, _):
                s, k = carry
                k, k1 = jax.random.split(k)
                acc, counts = filter_accelerations(f, s, nominal(s, k1, mode))
                s, (ps, _, _, pps, _) = world_step(dyn, s, acc)
                gap = jnp.sqrt(jnp.sum((ps[:, :, :, None] - ps[:, :, None]) ** 2, -1))
                pair = jnp.min(gap + 1e9 * jnp.eye(N_AGENTS))
                obs = (
                    jnp.min(
                        signed_distance(
                            ps, jnp.broadcast_to(s.obstacles, (3, *s.obstacles.shape)), xp=jnp
                        )
                    )
                    if n_obs
                    else jnp.inf
                )
                pred = (
                    jnp.min(jnp.sqrt(jnp.sum((ps - pps) ** 2, -1))) if dyn.has_predator else jnp.inf
                )
                return (s, k), (pair, obs, pred, counts[0])

            _, out = jax.lax.scan(body, (state, key), None, length=STEPS)
            return out

        out[name] = (f, jax.jit(partial(barrier_values, f)), partial(loop, f, dyn, n_obs))
    return out


@pytest.mark.parametrize("world", list(WORLDS))
@settings(max_examples=6, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(range(len(MODES))))
def test_property_no_constraint_violated(worlds, world, seed, mode):
    dim, n_obs, predator = WORLDS[world]
    f, barrier, loop = worlds[world]
    state = _sample(np.random.default_rng(seed), f, dim, n_obs, predator, barrier)
    pair, obs, _pred, counts = (
        np.asarray(x) for x in loop(state, jax.random.PRNGKey(seed % 2**31), mode)
    )
    assert pair.min() >= DMIN, f"{world} {MODES[mode]}: pair distance {pair.min():.4f}"
    assert obs.min() >= DMIN, f"{world} {MODES[mode]}: obstacle distance {obs.min():.4f}"
    # Braking is always available for the pairs and obstacles: nothing infeasible
    # there. (The predator's constraint is best effort: docs/safety.md.)
    if not predator:
        assert counts[:, COUNT_KEYS.index("infeasible_steps")].sum() == 0


EVASIONS = ("away", "sideways", "diagonal", "random", "junk")
"""Nominal accelerations of the pair that the faster predator pursues."""


def test_a_faster_predator_catches_a_filtered_pair_whatever_it_does():
    """Why PC 0 is best effort (docs/safety.md): a predator within the filter's own
    assumptions (|a| <= 1.875, |v| <= 2.5 against the agents' 1.5 and 2) that steers
    for the intercept point of agent 0 (velocity tracking, lead pursuit) comes within
    dpred_min of it from 20 away, under every nominal tried, filtered. The filter
    flags those steps infeasible rather than hiding them."""
    f = make_filter(2, predator=True)
    vp, ap = f.pred_vmax, f.pred_amax
    infeasible_key = COUNT_KEYS.index("infeasible_steps")

    def nominal(s, key, mode):
        away = s.pos - s.pred_pos
        u = away / jnp.linalg.norm(away, axis=-1, keepdims=True)
        side = jnp.stack([-u[..., 1], u[..., 0]], -1)
        rnd = jax.random.uniform(key, s.pos.shape, minval=-1.0, maxval=1.0)
        return jax.lax.switch(
            mode,
            [
                lambda: 1.5 * u,
                lambda: 1.5 * side,
                lambda: 1.5 * (u + side) / np.sqrt(2.0),
                lambda: 1.5 * rnd,
                lambda: 1e6 * rnd,
            ],
        )

    def predator(s):
        r, va = s.pos[:, :1] - s.pred_pos, s.vel[:, :1]
        # Intercept time t > 0 of |r + va t| = vp t (vp > |va|: one positive root).
        a = vp**2 - jnp.sum(va * va, -1, keepdims=True)
        b = jnp.sum(r * va, -1, keepdims=True)
        t = (b + jnp.sqrt(b * b + a * jnp.sum(r * r, -1, keepdims=True))) / a
        aim = r + va * t
        dv = vp * aim / jnp.linalg.norm(aim, axis=-1, keepdims=True) - s.pred_vel
        return ap * dv / jnp.maximum(jnp.linalg.norm(dv, axis=-1, keepdims=True), 1e-6)

    @jax.jit
    def chase(state, key, mode):
        def body(carry, _):
            s, k = carry
            k, k1 = jax.random.split(k)
            acc, counts = filter_accelerations(f, s, nominal(s, k1, mode))
            pos, vel, ps, _ = point_mass_substeps(
                s.pos, s.vel, acc, dt=f.dt, eta=f.eta, vmax=f.vmax, amax=f.amax
            )
            pa = predator(s)
            pp, pv, pps, _ = point_mass_substeps(
                s.pred_pos, s.pred_vel, pa, dt=f.dt, eta=f.eta, vmax=vp, amax=ap
            )
            s = s.replace(pos=pos, vel=vel, pred_pos=pp, pred_vel=pv, pred_acc=pa)
            gap = jnp.sqrt(jnp.sum((ps[:, :, :1] - pps) ** 2, -1))
            return (s, k), (jnp.min(gap), counts[0, infeasible_key])

        return jax.lax.scan(body, (state, key), None, length=STEPS)[1]

    state = flock([[[0.0, 0.0], [0.0, 3.0]]], np.zeros((1, 2, 2)), pred=[[[-20.0, 0.0]]])
    for mode, name in enumerate(EVASIONS):
        gap, infeasible = (np.asarray(x) for x in chase(state, jax.random.PRNGKey(mode), mode))
        assert gap[0] > f.dpred_min and gap.min() < f.dpred_min, f"{name}: {gap.min():.3f}"
        assert infeasible.sum() > 0, name


def test_evaluate_takes_a_filter_suffix():
    from neuroflock.workflows.evaluate import parse_controllers

    specs = parse_controllers("reynolds,reynolds@cbf,dmpc@none")
    assert [s.label for s in specs] == ["reynolds", "reynolds@cbf", "dmpc"]
    cfg = RunConfig()
    assert [s.config(cfg).safety.filter for s in specs] == ["none", "cbf", "none"]
    with pytest.raises(ConfigError, match="unknown safety filter 'shield'"):
        parse_controllers("reynolds@shield")
