"""CMPC and DMPC: hand gradients, the solver's promises, structure and closed loop.

The reference objective is the sum of the scenario's cost terms' reference values
(:mod:`neuroflock.costs`, written independently in the ``(n, d)`` layout); ``jax.grad``
of it is the oracle for the controllers' hand-derived gradients. Small shapes (n = 8
agents, T = 3 control steps, 2 flocks) keep the default suite fast: every jitted
function takes the controller as a static argument, so tests that build equal
controllers share one compilation. The paper-scale closed loop is
``@pytest.mark.slow``.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import ref_vg, vg
from neuroflock.controllers import make_controller
from neuroflock.controllers import mpc as mpc_mod
from neuroflock.controllers.solver import RULES, autodiff, project, solve
from neuroflock.core import geometry
from neuroflock.core.config import MPCConfig, RunConfig, ScenarioConfig, override, validate
from neuroflock.core.errors import ConfigError
from neuroflock.core.planar import planes
from neuroflock.core.state import FlockState
from neuroflock.plants import make_plant
from neuroflock.plants.point_mass import point_mass_substeps
from neuroflock.scenarios import get_scenario, scenario_of
from neuroflock.scenarios.obstacles import signed_distance_and_closest
from neuroflock.scenarios.predator import pursuit_acceleration
from neuroflock.simulation import make_dynamics, run_closed_loop

N = 8
T = 3
B = 2
AMAX = 1.5


def make_cfg(scenario: str, name: str, **mpc: object) -> RunConfig:
    """A small config; ``mpc`` overrides fields of the controller's MPCConfig."""
    cfg = RunConfig(
        scenario=ScenarioConfig(name=scenario, agents=N),
        controller=name,
        cmpc=MPCConfig(horizon=T, iterations=10),
        dmpc=MPCConfig(horizon=T, iterations=10, omega=30.0),
    )
    return override(cfg, {f"{name}.{k}": v for k, v in mpc.items()})


def controller(cfg: RunConfig):
    return make_controller(cfg, scenario_of(cfg))[0]


def make_state(scenario: str, seed: int = 0) -> FlockState:
    """A crowded, fast flock: pairs inside dmin and r, speeds near vmax (float64 under x64).

    Obstacles (a circle, a rotated rectangle, a padding row) and the predator sit among
    the agents so that every penalty is active somewhere.
    """
    scen = get_scenario(scenario)
    d = scen.dim
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-4.0, 4.0, (B, N, d))
    vel = rng.normal(size=(B, N, d))
    vel *= rng.uniform(0.8, 1.95, (B, N, 1)) / np.linalg.norm(vel, axis=-1, keepdims=True)
    obstacles = np.zeros((B, 0, 6))
    if scen.has_obstacles:
        rows = [[0, 1.0, 0.5, 1.5, 0, 0], [1, -2.0, -1.0, 1.0, 2.0, 0.6], [-1, 0, 0, 0, 0, 0]]
        obstacles = np.tile(np.array(rows, float), (B, 1, 1))
    pp = pv = pa = np.zeros((B, 0, d))
    if scen.has_predator:
        pp = rng.uniform(-3.0, 3.0, (B, 1, d))
        pv = rng.uniform(-1.0, 1.0, (B, 1, d))
        pa = rng.uniform(-1.0, 1.0, (B, 1, d))
    target = np.tile(np.full(d, 20.0), (B, 1)) if scen.has_target else np.zeros((B, d))
    f = jnp.asarray
    return FlockState(f(pos), f(vel), f(pp), f(pv), f(pa), f(obstacles), f(target))


def random_x(d: int, seed: int = 1, scale: float = 0.9) -> jax.Array:
    """Accelerations ``(T, d, B, N)`` strictly inside the amax ball."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(T, d, B, N))
    x *= (
        scale
        * AMAX
        * rng.uniform(0.1, 1.0, (T, 1, B, N))
        / np.linalg.norm(x, axis=1, keepdims=True)
    )
    return jnp.asarray(x)


@partial(jax.jit, static_argnums=0)
def step(ctrl, state, carry):
    return ctrl.step((), state, carry)


# (controller, scenario, penalty form, separation in J2-J4): every objective, every
# penalty form, the pursuit predator (CMPC through the plans, DMPC of its sensed
# centroid; constant velocity below), 2D and 3D.
GRAD_CASES = [
    ("cmpc", "basic", "smooth", False),
    ("cmpc", "collision", "exact", False),
    ("cmpc", "obstacles", "eps", True),
    ("cmpc", "predator", "exact", True),
    ("cmpc", "collision3d", "smooth", False),
    ("dmpc", "basic3d", "smooth", False),
    ("dmpc", "collision", "exact", False),
    ("dmpc", "obstacles", "smooth", False),
    ("dmpc", "predator", "eps", True),
]


@pytest.mark.parametrize(("name", "scenario", "form", "sep"), GRAD_CASES)
def test_hand_gradient_equals_autodiff(name: str, scenario: str, form: str, sep: bool) -> None:
    """Value and gradient equal the reference objective and its jax.grad (float64)."""
    with jax.enable_x64(True):
        ctrl = controller(make_cfg(scenario, name, penalty_form=form, separation_all=sep))
        state = make_state(scenario)
        x = random_x(ctrl.plant.dim)
        f, g = vg(ctrl, x, state)
        fr, gr = ref_vg(ctrl, x, state)
        assert f.dtype == jnp.float64 and f.shape == ((B,) if name == "cmpc" else (B, N))
        np.testing.assert_allclose(f, fr, rtol=1e-10)
        np.testing.assert_allclose(g, gr, rtol=1e-8, atol=1e-10 * float(jnp.max(jnp.abs(gr))))
        # The fixture exercises what the hand gradient must handle: the speed bound and,
        # for J2-J4, active collision and obstacle penalties.
        ps, vs = ctrl.plant.predict(state.pos, state.vel, jnp.transpose(x, (0, 2, 3, 1)))
        assert float(jnp.max(jnp.linalg.norm(vs, axis=-1))) > ctrl.plant.vmax - 1e-9
        ps = np.asarray(ps)  # (T, B, n, d)
        pair = np.linalg.norm(ps[:, :, :, None] - ps[:, :, None], axis=-1) + 1e9 * np.eye(N)
        assert pair.min() < 2.0
        if ctrl.scenario.has_obstacles:
            od = signed_distance_and_closest(jnp.asarray(ps), state.obstacles[None])[0]
            assert float(jnp.min(od)) < 0.0  # an agent inside an obstacle


@partial(jax.jit, static_argnums=0)
def vg_plans(ctrl, x, state, plans):
    return ctrl.value_and_grad(x, ctrl.context(state, plans))


@partial(jax.jit, static_argnums=0)
def ref_vg_plans(ctrl, x, state, plans):
    return autodiff(lambda y: ctrl.reference_cost(y, state, plans))(x)


# DMPC over a sensed neighbourhood: 2 nearest plus everyone within 3.5 in 5 slots (the
# masks differ per agent on the fixture), with and without plan sharing and cohesion
# over the nearest only.
SENSED = {"neighbors": 2, "sensing_radius": 3.5, "max_neighbors": 5}
SENSED_CASES = [
    ("basic", {}),
    ("collision", {"plan_sharing": True}),
    ("obstacles", {"cohesion_nearest": True}),
    ("predator", {"plan_sharing": True, "cohesion_nearest": True}),
]


@pytest.mark.parametrize(("scenario", "extra"), SENSED_CASES)
def test_sensed_dmpc_gradient_equals_autodiff(scenario: str, extra: dict) -> None:
    """The masked neighbourhood's hand gradient equals jax.grad of the agent costs."""
    with jax.enable_x64(True):
        ctrl = controller(make_cfg(scenario, "dmpc", penalty_form="exact", **SENSED, **extra))
        state = make_state(scenario)
        _, mask = ctrl.neighbourhood(state.pos)
        # Some agent has a slot outside its neighbourhood, some a sensed one beyond the 2.
        assert not bool(jnp.all(mask)) and bool(jnp.any(mask[..., 2:]))
        x, plans = random_x(ctrl.plant.dim), random_x(ctrl.plant.dim, seed=2)
        f, g = vg_plans(ctrl, x, state, plans)
        fr, gr = ref_vg_plans(ctrl, x, state, plans)
        np.testing.assert_allclose(f, fr, rtol=1e-10)
        np.testing.assert_allclose(g, gr, rtol=1e-8, atol=1e-10 * float(jnp.max(jnp.abs(gr))))
        if extra.get("plan_sharing"):
            # The neighbours' predictions follow the shared plans, not constant velocity.
            f0, _ = vg_plans(ctrl, x, state, jnp.zeros_like(plans))
            assert not np.allclose(f, f0)


def test_sensed_neighbourhood_mask() -> None:
    """Slots hold the nearest first; a slot is a neighbour iff among the k nearest or
    closer than the sensing radius."""
    ctrl = controller(make_cfg("basic", "dmpc", **SENSED))
    state = make_state("basic", seed=3)
    idx, mask = ctrl.neighbourhood(state.pos)
    pos = np.asarray(state.pos)
    dist = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) + 1e9 * np.eye(N)
    ranked = np.sort(dist, axis=-1)[..., :5]
    got = np.take_along_axis(dist, np.asarray(idx), axis=-1)
    np.testing.assert_allclose(got, ranked, rtol=1e-6)
    expect = (np.arange(5) < 2) | (ranked < 3.5)
    np.testing.assert_array_equal(np.asarray(mask), expect)


def test_obstacle_distance_matches_library() -> None:
    """The shared planar signed distance and gradient equal the obstacles module's and its
    jax.grad."""
    with jax.enable_x64(True):
        obs = make_state("obstacles").obstacles[:1]
        p = jnp.asarray(np.random.default_rng(5).uniform(-5.0, 4.0, (1, 200, 2)))
        dist, gx, gy = jax.jit(partial(geometry.obstacle_distance, xp=jnp))(
            p[..., 0], p[..., 1], obs[:, None]
        )

        def lib(q):
            return jnp.sum(signed_distance_and_closest(q, obs)[0][..., :2])

        ref = jax.jit(signed_distance_and_closest)(p, obs)[0]
        gref = jax.jit(jax.grad(lib))(p)
        np.testing.assert_allclose(dist, ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jnp.sum(gx[..., :2], -1), gref[..., 0], atol=1e-12)
        np.testing.assert_allclose(jnp.sum(gy[..., :2], -1), gref[..., 1], atol=1e-12)
        assert float(jnp.min(dist)) < 0.0  # some points inside
        assert np.all(np.asarray(gx[..., 2]) == 0.0)  # padding


@pytest.fixture(scope="module")
def collision_problem():
    """A crowded J2 problem with the exact penalty active, for CMPC and DMPC (float32)."""
    cfg = make_cfg("collision", "cmpc", penalty_form="exact")
    cm = controller(cfg)
    dm = controller(dataclasses.replace(cfg, controller="dmpc", dmpc=cfg.cmpc))
    return cm, dm, make_state("collision", seed=7)


@partial(jax.jit, static_argnums=(0, 1))
def solve_with(ctrl, settings, x, state):
    ctx = ctrl.context(state)
    return solve(lambda y: ctrl.value_and_grad(y, ctx), x, settings)


@pytest.mark.parametrize("rule", RULES)
def test_solver_rules_keep_amax_and_never_worsen(collision_problem, rule: str) -> None:
    """Every rule returns accelerations inside the amax ball and a monotone cost history
    (adaptive: the accepted cost; fixed and adam: the best iterate's), below the start."""
    cm, dm, state = collision_problem
    x0 = 3.0 * random_x(2, seed=8)  # partly outside the ball: projected first
    for ctrl in (cm, dm):
        s = dataclasses.replace(
            ctrl.solver,
            rule=rule,
            step=0.05 if rule == "adam" else 1e-4,
            iterations=15,
            history=True,
        )
        sol = solve_with(ctrl, s, x0, state)
        assert np.linalg.norm(np.asarray(sol.x), axis=1).max() <= AMAX * (1 + 1e-6)
        f0 = np.asarray(vg(ctrl, project(x0, AMAX, axis=1), state)[0])
        hist = np.asarray(sol.history)
        assert hist.shape == (15, *f0.shape) and np.all(np.isfinite(hist))
        assert np.all(np.diff(hist, axis=0) <= 0.0)
        np.testing.assert_array_equal(hist[-1], np.asarray(sol.cost))
        assert np.all(hist[-1] <= f0) and hist[-1].sum() < f0.sum()


@pytest.mark.parametrize("rule", ["fixed", "adam"])
def test_separable_cmpc_splits_into_dmpc(rule: str) -> None:
    """Target term and lambda only (no cohesion, rho = 0): CMPC's problem is the sum of
    the agents' DMPC problems, so the solutions agree elementwise (float64)."""
    with jax.enable_x64(True):
        common = {
            "rho": 0.0,
            "separation_all": False,
            "rule": rule,
            "step": 2e-4 if rule == "fixed" else 0.02,
            "decay": 1.0,  # constant steps, so the solution moves well away from zero
        }
        # CMPC's J_TS is a mean over the agents, DMPC's is the agent's own term.
        cm = controller(make_cfg("obstacles", "cmpc", **common, omega_t=10.0 * N))
        dm = controller(make_cfg("obstacles", "dmpc", **common, omega_t=10.0))
        cm = dataclasses.replace(cm, cohesion=0.0)
        dm = dataclasses.replace(dm, cohesion=0.0)
        state = make_state("obstacles", seed=11)
        state = state.replace(target=jnp.asarray([[6.0, -3.0], [-2.0, 5.0]]))
        ca, cc = step(cm, state, cm.init((), state))
        da, dc = step(dm, state, dm.init((), state))
        assert float(jnp.max(jnp.abs(ca))) > 0.1
        np.testing.assert_allclose(ca, da, atol=1e-6)
        np.testing.assert_allclose(cc.x, dc.x, atol=1e-6)
        np.testing.assert_allclose(cc.cost, jnp.sum(dc.cost, axis=-1), rtol=1e-9)


@pytest.mark.parametrize("scenario", ["basic", "predator"])
def test_dmpc_with_all_neighbours_has_cmpc_gradient(scenario: str) -> None:
    """Every other agent a neighbour, neighbours truly at zero acceleration: the gradient
    of agent i's DMPC cost wrt its own plan is n/2 times CMPC's gradient wrt agent i's
    plan when CMPC's pair weights are 2/n times DMPC's (sums over pairs; the smooth
    penalty is one, the exact penalty's norm is not)."""
    with jax.enable_x64(True):
        omega, rho, lam, s = 30.0, 1e3, 1.0, 2.0 / N
        dcfg = make_cfg(
            scenario,
            "dmpc",
            omega=omega,
            rho=rho,
            lam=lam,
            penalty_form="smooth",
            predator_model="constant_velocity",
        )
        dm = controller(override(dcfg, {"dmpc.neighbors": N - 1}))
        cm = controller(
            make_cfg(
                scenario,
                "cmpc",
                omega=s * omega,
                rho=s * rho,
                lam=s * lam,
                penalty_form="smooth",
                predator_model="constant_velocity",
            )
        )
        state = make_state(scenario, seed=13)
        # Speeds under vmax: zero acceleration is then exactly constant velocity.
        state = state.replace(vel=0.5 * state.vel)
        x = random_x(2, seed=14, scale=0.5)
        dg = vg(dm, x, state)[1]
        for i in (0, 5):
            only_i = jnp.zeros_like(x).at[..., i].set(x[..., i])
            cg = vg(cm, only_i, state)[1]
            np.testing.assert_allclose(cg[..., i] / s, dg[..., i], rtol=1e-9, atol=1e-9)
            assert float(jnp.max(jnp.abs(dg[..., i]))) > 1e-3


def test_exact_penalty_gradient_finite_at_zero_violation() -> None:
    """No pair closer than dmin and one pair exactly at dmin (zero violation): the exact
    penalty's gradient is finite and equals autodiff's, for both controllers."""
    with jax.enable_x64(True):
        state = make_state("collision")
        grid = 3.0 * np.stack([np.arange(N) % 4, np.arange(N) // 4], axis=-1).astype(float)
        grid[1] = grid[0] + np.array([2.0, 0.0])  # exactly dmin apart
        state = state.replace(pos=jnp.asarray(np.stack([grid] * B)), vel=0.0 * state.vel)
        x = jnp.zeros((T, 2, B, N))
        for name in ("cmpc", "dmpc"):
            ctrl = controller(make_cfg("collision", name, penalty_form="exact"))
            g = vg(ctrl, x, state)[1]
            gr = ref_vg(ctrl, x, state)[1]
            assert np.all(np.isfinite(np.asarray(g))) and np.all(np.isfinite(np.asarray(gr)))
            np.testing.assert_allclose(g, gr, atol=1e-9)


@pytest.mark.parametrize("form", ["exact", "smooth"])
def test_cmpc_pushes_a_close_pair_apart(form: str) -> None:
    """J2: a pair closer than dmin accelerates apart in one CMPC step."""
    state = make_state("collision", seed=4)
    grid = 5.0 * np.stack([np.arange(N) % 4, np.arange(N) // 4], axis=-1).astype(float)
    grid[1] = grid[0] + np.array([1.0, 0.3])  # 1.04 apart, dmin = 2
    state = state.replace(pos=jnp.asarray(np.stack([grid] * B)), vel=0.0 * state.vel + 0.3)
    cfg = make_cfg("collision", "cmpc", penalty_form=form, iterations=20, separation_all=False)
    ctrl = controller(cfg)
    acc, _ = step(ctrl, state, ctrl.init((), state))
    rel = np.asarray(acc[:, 0] - acc[:, 1])
    axis = (grid[0] - grid[1]) / np.linalg.norm(grid[0] - grid[1])
    assert np.all(rel @ axis > 0.5)  # a strong push along the pair's axis


# Fields some objective uses, each with a value the defaults do not have, and the
# fields each scenario's objective depends on (Eq. 10a-d, plus J1's separation in J2-J4
# when ``separation_all`` is on, as by default).
TERMS = {
    "omega": 500.0,
    "r": 3.0,
    "rho": 10.0,
    "scenario.dmin": 2.5,
    "omega_t": 1.0,
    "scenario.dpred_min": 6.0,
}
SEPARATION = {"omega", "r"}
USES = {
    "basic": SEPARATION,
    "collision": {"rho", "scenario.dmin"},
    "obstacles": {"rho", "scenario.dmin", "omega_t"},
    "predator": {"rho", "scenario.dmin", "scenario.dpred_min"},
}
WEIGHT_FIELDS = ("omega", "r", "rho", "omega_t", "lam", "dmin", "dpred_min")


@partial(jax.jit, static_argnums=0)
def cost_with_weights(template, weights: dict, x, state):
    """``template``'s total cost with its numeric weights replaced by traced ones, so
    that every weight setting shares the template's compilation."""
    ctrl = dataclasses.replace(template, weights=dataclasses.replace(template.weights, **weights))
    return jnp.sum(ctrl.value_and_grad(x, ctrl.context(state))[0])


@pytest.mark.parametrize("name", ["cmpc", "dmpc"])
def test_objective_is_chosen_by_config(name: str) -> None:
    """Each scenario's cost reacts to its own terms and to no other term (the authors'
    fitness was hard-wired to the predator variant whatever the config said)."""
    x = random_x(2, seed=9)
    cases = [
        (sc, True, uses | (SEPARATION if sc != "basic" else set())) for sc, uses in USES.items()
    ]
    cases.append(("collision", False, USES["collision"]))  # the paper's literal Eq. 10b
    for scenario, sep, uses in cases:
        state = make_state(scenario, seed=6)
        template = controller(make_cfg(scenario, name, separation_all=sep))

        def cost(key: str | None, scenario=scenario, sep=sep, template=template, state=state):
            cfg = make_cfg(scenario, name, separation_all=sep)
            if key is not None:
                cfg = override(cfg, {key if "." in key else f"{name}.{key}": TERMS[key]})
            ctrl = controller(cfg)
            # Only the weights may differ from the template: they carry the config.
            assert ctrl == dataclasses.replace(template, weights=ctrl.weights)
            w = {f: jnp.asarray(getattr(ctrl.weights, f)) for f in WEIGHT_FIELDS}
            return float(cost_with_weights(template, w, x, state))

        base = cost(None)
        for key in TERMS:
            changed = cost(key)
            if key in uses:
                assert abs(changed - base) > 1e-6 * abs(base), (scenario, sep, key)
            else:
                assert changed == base, (scenario, sep, key)


def test_predator_model_changes_cmpc_cost() -> None:
    """CMPC's J4 cost depends on the predator model inside the prediction."""
    state = make_state("predator", seed=10)
    x = random_x(2, seed=12)
    cfg = override(make_cfg("predator", "cmpc"), {"scenario.dpred_min": 6.0})
    pursuit = controller(cfg)
    cv = controller(override(cfg, {"cmpc.predator_model": "constant_velocity"}))
    assert pursuit.predator_model == "pursuit" and cv.predator_model == "constant_velocity"
    f_p = np.asarray(vg(pursuit, x, state)[0])
    f_cv = np.asarray(vg(cv, x, state)[0])
    assert np.all(np.abs(f_p - f_cv) > 1e-3 * np.abs(f_p))


@pytest.mark.parametrize("name", ["cmpc", "dmpc"])
def test_warm_start_is_previous_solution_shifted(name: str) -> None:
    """The next solve starts from the carried plan shifted by one control step (the last
    step repeated): with a vanishing step size it returns exactly that start."""
    ctrl = controller(make_cfg("collision", name, rule="fixed", step=1e-30))
    state = make_state("collision", seed=3)
    carry = ctrl.init((), state)
    x1 = np.asarray(random_x(2, seed=15))
    _, carry2 = step(ctrl, state, dataclasses.replace(carry, x=jnp.asarray(x1)))
    np.testing.assert_allclose(np.asarray(carry2.x), np.concatenate([x1[1:], x1[-1:]]), atol=1e-7)
    np.testing.assert_allclose(mpc_mod.warm_start(jnp.asarray(x1))[0], x1[1])


@pytest.mark.parametrize(("scenario", "name"), [("obstacles", "cmpc"), ("basic3d", "dmpc")])
def test_simulate_runs(scenario: str, name: str) -> None:
    """The public API runs MPC with obstacles and target / in 3D; bounds hold."""
    from neuroflock.api import simulate

    cfg = override(make_cfg(scenario, name, iterations=3), {"runs": 2, "time": 0.9})
    res = simulate(cfg)
    acc = res.trajectory.acc
    assert acc.shape == (2, 3, N, get_scenario(scenario).dim)
    assert np.all(np.isfinite(res.trajectory.pos))
    assert np.linalg.norm(acc, axis=-1).max() <= AMAX * (1 + 1e-5)
    assert np.linalg.norm(res.trajectory.vel, axis=-1).max() <= 2.0 * (1 + 1e-5)


# Paper Table I/II CMPC means with the paper's SDs as the tolerance, Table III's DNC-DNN
# rates as the bar CMPC (the teacher) must clear (the paper gives no CMPC row).
@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["basic", "collision", "obstacles", "predator"])
def test_closed_loop_acceptance(scenario: str) -> None:
    """Paper scale: 30 agents, 100 time units, evaluation seed 0 runs 0..19."""
    from neuroflock.api import simulate

    base = RunConfig(scenario=ScenarioConfig(name=scenario), runs=20, seed=0, time=100.0)
    m = simulate(dataclasses.replace(base, controller="cmpc")).metrics
    d = m.final_diameter_mean
    if scenario == "basic":
        assert abs(d - 22.0111) <= 2.6494 and m.final_vc_mean <= 0.06
    elif scenario == "collision":
        assert m.ic_count == 0 and abs(d - 21.4441) <= 1.8788
    elif scenario == "obstacles":
        assert m.oc_rate <= 0.0093
    else:
        assert m.pc_rate <= 0.0485
    # DMPC need not be good (the paper's fragments on collision) but must work.
    md = simulate(dataclasses.replace(base, controller="dmpc")).metrics
    assert np.isfinite(md.final_diameter_mean) and np.isfinite(md.final_vc_mean)


def test_predicted_pursuit_equals_the_simulated_rule() -> None:
    """CMPC's planar predator prediction (one implementation, also inside the reference
    cost) equals the library's pursuit rule and point-mass substeps, step by step."""
    with jax.enable_x64(True):
        ctrl = controller(make_cfg("predator", "cmpc"))
        state = make_state("predator", seed=2)
        x = random_x(2, seed=3)
        acc = jnp.transpose(x, (0, 2, 3, 1))
        ps, _ = ctrl.plant.predict(state.pos, state.vel, acc)  # (T, B, n, d)
        ctx = ctrl.context(state)
        got = jnp.stack(ctrl._predator(planes(ps), ctx)[0], axis=-1)  # (T, B, P, d)
        p, v, a = state.pred_pos, state.pred_vel, state.pred_acc
        plant = ctrl.plant
        for t, agents in enumerate(jnp.concatenate([state.pos[None], ps[:-1]])):
            a = pursuit_acceleration(agents, p, a, ctrl.predator_amax)
            p, v, _, _ = point_mass_substeps(
                p,
                v,
                a,
                dt=plant.dt,
                eta=plant.eta,
                vmax=ctrl.predator_vmax,
                amax=ctrl.predator_amax,
            )
            np.testing.assert_allclose(got[t], p, rtol=1e-12, atol=1e-12)
        assert float(jnp.max(jnp.abs(got[-1] - state.pred_pos))) > 0.1  # it moved


def _head_on(sensing_radius: float) -> float:
    """Two rows of three agents (plus one behind each) closing head-on at 3 m/s, 14 m
    apart; each agent's 3 nearest are its own row. Returns the least distance between
    the rows over 30 control steps of DMPC (collision scenario, its default weights)."""
    rows = np.array([[-7.0, -2.5], [-7.0, 0.0], [-7.0, 2.5], [-9.5, 0.0]])
    pos = np.concatenate([rows, -rows])[None]
    vel = np.concatenate([np.tile([1.5, 0.0], (4, 1)), np.tile([-1.5, 0.0], (4, 1))])[None]
    cfg = override(
        RunConfig(scenario=ScenarioConfig(name="collision", agents=N), controller="dmpc"),
        {"dmpc.neighbors": 3, "dmpc.sensing_radius": sensing_radius, "dmpc.max_neighbors": 7},
    )
    scen = scenario_of(cfg)
    ctrl, params = make_controller(cfg, scen)
    dyn = make_dynamics(make_plant(cfg.plant, scen.dim), scen, cfg.scenario.predator_factor)
    z = np.zeros((1, 0, 2))
    state = FlockState(
        *(jnp.asarray(a) for a in (pos, vel, z, z, z, np.zeros((1, 0, 6)))), jnp.zeros((1, 2))
    )
    traj = run_closed_loop(ctrl, params, state, dyn, 30)
    p = traj.pos[0]  # (K eta + 1, 8, 2)
    return float(np.linalg.norm(p[:, :4, None] - p[:, None, 4:], axis=-1).min())


def test_dmpc_sensing_radius_keeps_a_head_on_pair_apart() -> None:
    """Agents outside each other's k nearest but inside the sensing radius avoid each
    other; with the k nearest alone they meet too late and collide."""
    dmin = ScenarioConfig().dmin
    assert _head_on(10.0) >= dmin
    assert _head_on(0.0) < dmin


def _pursuit_of(agents: np.ndarray, state: FlockState, ctrl, b: slice) -> np.ndarray:
    """The world's rule rolled over the horizon: flock ``b``'s predator chasing the
    centroid of ``agents`` ``(T, B, k, d)`` (their positions at the start of each
    control step); its positions after each step ``(T, B, P, d)``."""
    p, v, a = state.pred_pos[b], state.pred_vel[b], state.pred_acc[b]
    plant, out = ctrl.plant, []
    for now in agents:
        a = pursuit_acceleration(jnp.asarray(now), p, a, ctrl.predator_amax)
        p, v, _, _ = point_mass_substeps(
            p, v, a, dt=plant.dt, eta=plant.eta, vmax=ctrl.predator_vmax, amax=ctrl.predator_amax
        )
        out.append(np.asarray(p))
    return np.stack(out)


@partial(jax.jit, static_argnums=0)
def predator_paths(ctrl, state):
    """DMPC's predicted predator, each agent's own: ``(T, B, n, P, d)``."""
    return jnp.stack(ctrl.context(state).pred_path, axis=-1)


def test_dmpc_predicts_the_pursuit_of_its_sensed_centroid() -> None:
    """DMPC's predicted predator is the world's pursuit rule chasing the centroid of what
    the agent senses: itself and its masked neighbourhood at constant velocity. With
    every agent a neighbour that is the simulated rule's own rollout; the constant-
    velocity prediction (the old one) misses it by metres."""
    with jax.enable_x64(True):
        state = make_state("predator", seed=4)
        state = state.replace(vel=0.5 * state.vel)  # under vmax: zero acceleration is CV
        cdt = 3 * 0.1
        steps = cdt * np.arange(T)[:, None, None, None]
        cv = np.asarray(state.pos)[None] + steps * np.asarray(state.vel)[None]  # (T, B, n, d)
        full = controller(make_cfg("predator", "dmpc", neighbors=N - 1))
        assert full.predator_model == "pursuit"  # the default
        got = np.asarray(predator_paths(full, state))
        want = _pursuit_of(cv, state, full, slice(None))  # (T, B, 1, d)
        np.testing.assert_allclose(got, np.broadcast_to(want[:, :, None], got.shape), atol=1e-9)
        old = controller(
            make_cfg("predator", "dmpc", neighbors=N - 1, predator_model="constant_velocity")
        )
        straight = np.asarray(predator_paths(old, state))
        assert np.max(np.abs(straight - got)) > 0.5
        # A sensed neighbourhood: agent i's predator chases its own neighbourhood's centroid.
        sensed = controller(make_cfg("predator", "dmpc", **SENSED))
        idx, mask = (np.asarray(a) for a in sensed.neighbourhood(state.pos))
        got = np.asarray(predator_paths(sensed, state))
        sizes = set()
        for b in range(B):
            for i in range(N):
                members = [i, *idx[b, i][mask[b, i]]]
                sizes.add(len(members))
                want = _pursuit_of(cv[:, b : b + 1, members], state, sensed, slice(b, b + 1))
                np.testing.assert_allclose(got[:, b, i], want[:, 0], atol=1e-9)
        assert len(sizes) > 1  # the neighbourhoods differ in size
        # predator_centroid = "flock": every agent's predator chases the whole flock's.
        shared = controller(make_cfg("predator", "dmpc", predator_centroid="flock", **SENSED))
        got = np.asarray(predator_paths(shared, state))
        want = _pursuit_of(cv, state, shared, slice(None))
        np.testing.assert_allclose(got, np.broadcast_to(want[:, :, None], got.shape), atol=1e-9)
    with pytest.raises(ConfigError, match="predator_centroid"):
        validate(make_cfg("predator", "dmpc", predator_centroid="nearest"))
