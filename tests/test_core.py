"""Plant, sampler, neighbours, runner, determinism and Reynolds closed loop."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from neuroflock.controllers import make_controller
from neuroflock.controllers.solver import project
from neuroflock.core.config import PlantConfig, RunConfig, ScenarioConfig
from neuroflock.core.state import bound_norm
from neuroflock.plants import make_plant
from neuroflock.plants.point_mass import point_mass_substeps
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.scenarios.predator import pursuit_acceleration
from neuroflock.scenarios.sampling import run_rng, safe_distance, sample_positions
from neuroflock.simulation import make_dynamics, run_closed_loop
from neuroflock.spatial.metrics import components, diameter, velocity_convergence
from neuroflock.spatial.neighbors import knn

PLANT = PlantConfig()


@dataclasses.dataclass(frozen=True)
class ZeroController:
    """Commands zero acceleration: the flock must move in straight lines."""

    name: str = "zero"

    def init(self, params, state):
        return ()

    def step(self, params, state, carry):
        return jnp.zeros_like(state.pos), carry


def test_control_steps_from_time():
    assert RunConfig(time=100.0).control_steps == 334
    assert RunConfig(time=0.3).control_steps == 1
    assert RunConfig(time=0.31).control_steps == 2
    assert RunConfig(time=30.0).control_steps == 100


def test_zero_acceleration_is_straight_line_motion():
    cfg = RunConfig(runs=2, time=6.0)
    state = initial_state(cfg)
    dyn = make_dynamics(make_plant(cfg.plant, 2), get_scenario("basic"), 1.25)
    traj = run_closed_loop(ZeroController(), (), state, dyn, cfg.control_steps)
    # Initial speeds are below vmax, so no bound acts: velocities never change ...
    np.testing.assert_array_equal(traj.vel, np.broadcast_to(traj.vel[:, :1], traj.vel.shape))
    # ... and positions lie on p0 + t v0 up to float32 round-off (XLA may fuse a*b+c).
    t = cfg.plant.dt * np.arange(traj.pos.shape[1])[None, :, None, None]
    line = np.asarray(state.pos, np.float64)[:, None] + t * np.asarray(state.vel)[:, None]
    np.testing.assert_allclose(traj.pos, line, rtol=0, atol=1e-4)


# A few fixed flock sizes: the jitted plant step compiles once per size, not once per
# example (a new shape per example made this test recompile 40 times, about 5 s).
SIZES = (1, 3, 8)
coordinate = st.floats(-50, 50, width=32)


@st.composite
def flocks(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pos, vel, acc)``, each ``(n, 2)`` float32 with ``n`` one of :data:`SIZES`."""
    n = draw(st.sampled_from(SIZES))
    vectors = st.lists(st.tuples(coordinate, coordinate), min_size=n, max_size=n)
    return tuple(np.array(draw(vectors), dtype=np.float32) for _ in range(3))


substeps = jax.jit(
    functools.partial(
        point_mass_substeps, dt=PLANT.dt, eta=PLANT.eta, vmax=PLANT.vmax, amax=PLANT.amax
    )
)


@settings(max_examples=40, deadline=None)
@given(flock=flocks())
def test_bounds_hold_for_random_inputs(flock):
    pos, vel, acc = flock
    vel0 = np.asarray(bound_norm(jnp.asarray(vel), PLANT.vmax))
    _p, _v, _ps, vs = substeps(jnp.asarray(pos), jnp.asarray(vel0), jnp.asarray(acc))
    speeds = np.linalg.norm(np.asarray(vs), axis=-1)
    assert np.all(speeds <= PLANT.vmax * (1 + 1e-6))
    # The applied acceleration (dv/dt before the speed bound) never exceeds amax.
    a = np.asarray(bound_norm(jnp.asarray(acc), PLANT.amax))
    assert np.all(np.linalg.norm(a, axis=-1) <= PLANT.amax * (1 + 1e-6))
    # Where the speed bound does not act, dv = dt * a exactly as commanded.
    free = np.linalg.norm(vel0 + PLANT.dt * a, axis=-1) < PLANT.vmax * 0.999
    np.testing.assert_allclose(np.asarray(vs[0])[free], (vel0 + PLANT.dt * a)[free], atol=1e-5)


def test_bound_norm_keeps_direction_and_small_vectors():
    x = jnp.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    y = np.asarray(bound_norm(x, 1.0))
    np.testing.assert_allclose(y[0], [0.6, 0.8], rtol=1e-6)
    np.testing.assert_array_equal(y[1:], np.asarray(x[1:]))
    g = jax.grad(lambda z: jnp.sum(bound_norm(z, 1.0)))(jnp.zeros((1, 2)))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("bound", ["bound_norm", "project"])
def test_bound_never_turns_a_huge_vector_into_zero(bound):
    """|x|^2 overflows float32 above ~1.8e19: such vectors (and infinite ones) still come
    out at the bound in their direction, never as 0 (#17: --set cmpc.step=1e30)."""
    f = bound_norm if bound == "bound_norm" else project
    x = jnp.array(
        [[1e30, 1e30], [-3e20, 4e20], [np.inf, -5.0], [np.inf, -np.inf], [1e19, 0.0]],
        jnp.float32,
    )
    y = np.asarray(f(x, 1.5))
    np.testing.assert_allclose(np.linalg.norm(y, axis=-1), 1.5, rtol=1e-6)
    expect = np.array([[1, 1], [-3, 4], [1, 0], [1, -1], [1, 0]], float)
    expect *= 1.5 / np.linalg.norm(expect, axis=-1, keepdims=True)
    np.testing.assert_allclose(y, expect, rtol=1e-6, atol=1e-7)


class CountingRng:
    """A numpy Generator that counts the sampler's draws (one ``uniform`` call per draw)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng, self.draws = rng, 0

    def uniform(self, *args, **kwargs):
        self.draws += 1
        return self.rng.uniform(*args, **kwargs)


@pytest.mark.parametrize("n", [30, 35, 100, 10_000])
def test_sampler_keeps_safe_distance_and_is_fast(n):
    s = ScenarioConfig(agents=n)
    spacing = safe_distance(s.dmin, PLANT.amax, s.vel_low, s.vel_high, 2)
    assert spacing >= s.dmin
    rng = CountingRng(run_rng(7, 0))
    pos = sample_positions(rng, n, 2, s.box_side(), spacing)
    # Fast, counted instead of timed: at the scenarios' density an agent is redrawn
    # rarely (1.17 draws per agent at 30, 1.41 at 10,000), and each draw checks only
    # the 3^d grid cells around it, so the work grows linearly with n.
    assert n <= rng.draws < 2 * n
    np.testing.assert_array_equal(pos, sample_positions(run_rng(7, 0), n, 2, s.box_side(), spacing))
    half = s.box_side() / 2
    assert np.all(np.abs(pos) <= half)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pos).query(pos, k=2)
    assert d[:, 1].min() >= spacing


def test_box_grows_with_agents_at_constant_density():
    assert ScenarioConfig(agents=30).box_side() == 30.0
    assert ScenarioConfig(agents=35).box_side() == 30.0
    side = ScenarioConfig(agents=120).box_side()
    assert math.isclose(side * side / 120, 900 / 30)


def test_initial_state_is_seeded_and_run_indexed():
    cfg = RunConfig(scenario=ScenarioConfig(name="predator"), runs=4, seed=3)
    a, b = initial_state(cfg), initial_state(cfg)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    alone = initial_state(dataclasses.replace(cfg, runs=1, first_run=2))
    np.testing.assert_array_equal(np.asarray(alone.pos[0]), np.asarray(a.pos[2]))
    other = initial_state(dataclasses.replace(cfg, seed=4))
    assert not np.array_equal(np.asarray(other.pos), np.asarray(a.pos))
    # Agents do not depend on the scenario, so every scenario of a seed shares them.
    basic = initial_state(dataclasses.replace(cfg, scenario=ScenarioConfig(name="basic")))
    np.testing.assert_array_equal(np.asarray(basic.pos), np.asarray(a.pos))
    # Predator starts at rest, predator_distance from the flock centre.
    d = np.linalg.norm(np.asarray(a.pred_pos[:, 0]) - np.asarray(a.pos).mean(axis=1), axis=-1)
    np.testing.assert_allclose(d, 50.0, rtol=1e-5)
    assert np.all(np.asarray(a.pred_vel) == 0)


def test_obstacle_scenario_state():
    cfg = RunConfig(scenario=ScenarioConfig(name="obstacles", obstacles=10), runs=2)
    s = initial_state(cfg)
    assert s.obstacles.shape == (2, 10, 6)
    np.testing.assert_allclose(np.asarray(s.target), 70 / math.sqrt(2), rtol=1e-6)


def test_knn_matches_brute_force_and_breaks_ties_by_index():
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(2, 40, 2)).astype(np.float32)
    idx = np.asarray(knn(jnp.asarray(pos), 5))
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    d[:, np.arange(40), np.arange(40)] = np.inf
    ref = np.argsort(d, axis=-1, kind="stable")[..., :5]
    np.testing.assert_array_equal(idx, ref)
    # Agent 0 at the centre of a square: all four at distance 1; lower indices first.
    square = jnp.array([[[0.0, 0.0], [1, 0], [0, 1], [-1, 0], [0, -1], [5, 5]]])
    np.testing.assert_array_equal(np.asarray(knn(square, 3))[0, 0], [1, 2, 3])
    with pytest.raises(ValueError, match="neighbours"):
        knn(square, 6)


@pytest.mark.parametrize("layout", ["dense", "sparse", "lattice", "clustered", "3d"])
def test_large_flock_knn_paths_equal_dense(monkeypatch, layout):
    """Grid candidates, their exact patching and the blocked fallback all give the dense answer."""
    import neuroflock.spatial.neighbors as nb

    rng = np.random.default_rng(1)
    if layout == "dense":
        pts = rng.uniform(-20, 20, size=(600, 2))  # overfull cells: patch or fallback
    elif layout == "sparse":
        pts = rng.uniform(-200, 200, size=(600, 2))  # isolated agents: coarser grid
    elif layout == "lattice":
        g = np.stack(np.meshgrid(np.arange(25), np.arange(24)), -1).reshape(-1, 2)
        pts = 2.5 * g  # many exact ties: lower index must win
    elif layout == "clustered":
        pts = np.concatenate([rng.normal(0, 3, (500, 2)), rng.uniform(-300, 300, (100, 2))])
    else:
        pts = rng.uniform(-30, 30, size=(600, 3))
    pts = jnp.asarray(pts.astype(np.float32))
    n = pts.shape[0]
    dense = np.asarray(nb._knn_rows(pts, jnp.arange(n), pts, 5))
    monkeypatch.setattr(nb, "DENSE_MAX", 100)
    monkeypatch.setattr(nb, "BLOCK", 128)  # 600 is not a multiple: exercises padding
    np.testing.assert_array_equal(np.asarray(nb.knn(pts[None], 5))[0], dense)
    np.testing.assert_array_equal(np.asarray(nb._knn_blocked(pts, 5)), dense)


def test_predator_pursuit_is_zero_safe():
    pos = jnp.array([[[1.0, 1.0], [3.0, 1.0]]])
    pred = jnp.array([[[2.0, 1.0]]])  # exactly at the centroid
    prev = jnp.array([[[0.0, 1.5]]])
    a = pursuit_acceleration(pos, pred, prev, 1.875)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(prev))
    a = pursuit_acceleration(pos, jnp.array([[[2.0, 5.0]]]), prev, 1.875)
    np.testing.assert_allclose(np.asarray(a), [[[0.0, -1.875]]], rtol=1e-6)
    g = jax.grad(lambda p: jnp.sum(pursuit_acceleration(pos, p, prev, 1.0)))(pred)
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.fixture(scope="module")
def reynolds_runs():
    """Reynolds, 30 agents x 8 flocks x 100 time units (shared by the tests below)."""
    cfg = RunConfig(runs=8, time=100.0)
    scen = get_scenario("basic")
    ctrl, params = make_controller(cfg, scen)
    dyn = make_dynamics(make_plant(cfg.plant, 2), scen, 1.25)
    state = initial_state(cfg)
    return cfg, ctrl, params, dyn, run_closed_loop(ctrl, params, state, dyn, cfg.control_steps)


def test_reynolds_flocks(reynolds_runs):
    cfg, *_, traj = reynolds_runs
    vc0 = velocity_convergence(traj.vel[:, 0])
    vc = velocity_convergence(traj.vel[:, -1])
    assert np.all(vc <= 0.2 * vc0), (vc, vc0)
    assert np.all(diameter(traj.pos[:, -1]) < diameter(traj.pos[:, 0]))
    assert all(components(traj.pos[b, -1], cfg.scenario.r) == 1 for b in range(8))


def test_same_seed_same_trajectory_and_batch_independence(reynolds_runs):
    cfg, ctrl, params, dyn, traj = reynolds_runs
    again = run_closed_loop(ctrl, params, initial_state(cfg), dyn, cfg.control_steps)
    np.testing.assert_array_equal(again.pos, traj.pos)
    np.testing.assert_array_equal(again.acc, traj.acc)
    alone = initial_state(dataclasses.replace(cfg, runs=1, first_run=5))
    one = run_closed_loop(ctrl, params, alone, dyn, 20)
    np.testing.assert_allclose(one.pos[0], traj.pos[5, : one.pos.shape[1]], atol=1e-4)
    np.testing.assert_allclose(one.vel[0], traj.vel[5, : one.vel.shape[1]], atol=1e-4)


def test_trajectory_layout(reynolds_runs):
    cfg, *_, traj = reynolds_runs
    k, eta = cfg.control_steps, cfg.plant.eta
    assert traj.pos.shape == (8, k * eta + 1, 30, 2)
    assert traj.acc.shape == (8, k, 30, 2)
    assert traj.control_pos().shape == (8, k + 1, 30, 2)
    assert np.all(np.linalg.norm(traj.acc, axis=-1) <= cfg.plant.amax * (1 + 1e-6))


def test_progress_bars_redraw_rarely_into_a_log():
    """A bar written to a file (not a terminal) redraws every 30 s, not 10 times a
    second; on a terminal tqdm's own interval stays."""
    import io

    from neuroflock.core.progress import LOG_INTERVAL, progress_bar

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    log = io.StringIO()
    with progress_bar(total=1000, file=log) as bar:
        for _ in range(1000):
            bar.update(1)
        assert bar.mininterval == LOG_INTERVAL
    assert log.getvalue().count("\r") <= 3  # first draw, final draw
    with progress_bar(total=10, file=Tty()) as bar:
        assert bar.mininterval < 1
