"""Quadrotor plant (paper Eq. 11-12) and its cascaded PID (SPEC section 1)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.controllers import make_controller
from neuroflock.core.config import (
    PlantConfig,
    QuadrotorConfig,
    RunConfig,
    ScenarioConfig,
    dumps_toml,
    from_dict,
    override,
)
from neuroflock.core.errors import ConfigError
from neuroflock.plants import PointMass, Quadrotor, make_plant
from neuroflock.plants.quadrotor import (
    fly_jit,
    full_state,
    hover_speed,
    hover_state,
    inputs_from_rotors,
    rk4_step,
    rotor_speeds,
    split_state,
    step_response,
)
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.simulation import _run_chunk, make_dynamics, run_closed_loop

Q = QuadrotorConfig()


@pytest.fixture(scope="module")
def integrate():
    """Jitted open-loop RK4: ``(x0, u, omega_r, h, steps) -> x`` after ``steps`` steps.

    ``steps`` and ``h`` are traced, so one compile serves every test (per dtype).
    """

    @jax.jit
    def run(x0, u, omega_r, h, steps):
        return jax.lax.fori_loop(0, steps, lambda _, x: rk4_step(x, u, omega_r, h, Q), x0)

    return run


@pytest.fixture(scope="module")
def roundtrip():
    """Jitted Eq. 12 inverse then forward: inputs -> rotor speeds -> delivered inputs."""

    @jax.jit
    def run(u):
        omega = rotor_speeds(u, Q)
        return omega, inputs_from_rotors(omega, Q)[0]

    return run


def test_hover_thrust_holds_position(integrate):
    with jax.enable_x64(True):
        omega = jnp.full(4, hover_speed(Q), jnp.float64)
        u, omega_r = inputs_from_rotors(omega, Q)
        np.testing.assert_allclose(np.asarray(u), [Q.mass * Q.g, 0, 0, 0], atol=1e-12)
        pos0 = np.array([1.0, -2.0, 3.0])
        x0 = full_state(jnp.asarray(pos0), jnp.zeros(3), jnp.zeros(6))
        for steps in (50, 100, 200):  # up to 2 s
            x = np.asarray(integrate(x0, u, omega_r, 0.01, steps))
            assert np.abs(x[0:6:2] - pos0).max() < 1e-6
            assert np.abs(x[6:]).max() < 1e-9


def test_zero_thrust_falls_at_g(integrate):
    x0 = full_state(jnp.array([0.5, 0.0, 10.0]), jnp.zeros(3), jnp.zeros(6))
    for steps in (10, 50, 100):
        t = 0.01 * steps
        x = np.asarray(integrate(x0, jnp.zeros(4), jnp.zeros(()), 0.01, steps))
        assert x[4] == pytest.approx(10.0 - 0.5 * Q.g * t**2, abs=1e-4)
        assert x[5] == pytest.approx(-Q.g * t, abs=1e-4)
        np.testing.assert_allclose(x[[0, 2]], [0.5, 0.0], atol=1e-6)


def test_rk4_error_shrinks_at_fourth_order(integrate):
    # Constant inputs from a tilted, spinning state: a smooth, fully coupled trajectory.
    with jax.enable_x64(True):
        x0 = jnp.array([0.0, 1.0, 0.0, -0.5, 0.0, 0.2, 0.3, 2.0, -0.2, -1.5, 0.1, 1.0])
        u = jnp.array([1.1 * Q.mass * Q.g, 2e-3, -3e-3, 1e-3])
        omega_r = jnp.asarray(30.0)
        T = 0.8
        ref = integrate(x0, u, omega_r, T / 1280, 1280)
        errs = [float(jnp.abs(integrate(x0, u, omega_r, T / k, k) - ref).max()) for k in (20, 40)]
    assert errs[1] < errs[0]
    assert errs[0] / errs[1] > 12.0, errs


def test_rotor_mapping_inverts_eq12_and_clamps(roundtrip):
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        hover = Q.mass * Q.g
        u = np.column_stack(
            [
                rng.uniform(0.5, 1.5, 50) * hover,
                rng.uniform(-0.1, 0.1, 50),
                rng.uniform(-0.1, 0.1, 50),
                rng.uniform(-0.01, 0.01, 50),
            ]
        )
        # Out of reach: speeds stay in [0, omega_max]; thrust is kept, torque shrinks.
        far = np.array([[hover, 5.0, 0.0, 0.0], [3 * hover, 0.0, 0.0, 0.0], [-1.0, 0, 0, 0]])
        omega, back = (np.asarray(a) for a in roundtrip(jnp.asarray(np.vstack([u, far]))))
    np.testing.assert_allclose(back[:50], u, rtol=1e-9, atol=1e-12)
    assert omega.min() >= 0.0 and omega.max() <= Q.omega_max * (1 + 1e-12)
    got = back[50:]
    assert got[0, 0] == pytest.approx(hover) and 0 < got[0, 1] < 5.0
    assert got[1, 0] == pytest.approx(4 * Q.b * Q.omega_max**2)
    assert np.all(got[2] == 0.0)


def test_gyroscopic_speed_sign_convention():
    omega = jnp.array([200.0, 210.0, 220.0, 240.0])
    assert float(inputs_from_rotors(omega, Q)[1]) == pytest.approx(210 + 240 - 200 - 220)
    paper = dataclasses.replace(Q, omega_r="sum")
    assert float(inputs_from_rotors(omega, paper)[1]) == pytest.approx(870.0)


@pytest.mark.parametrize("axis", [0, 1])
def test_pid_horizontal_step_meets_acceptance(axis):
    step = [0.0, 0.0, 0.0]
    step[axis] = 1.0
    r = step_response(tuple(step), Q, duration=3.0, h=0.01)
    assert r.rise <= 0.5
    assert r.overshoot <= 20.0
    assert r.settle <= 2.0
    assert r.max_tilt <= 30.0
    # The achieved acceleration stays on the step's axis.
    others = [k for k in range(3) if k != axis]
    assert np.abs(r.acc[:, others]).max() < 0.05


def test_pid_vertical_step():
    r = step_response((0.0, 0.0, 1.0), Q, duration=3.0, h=0.01)
    assert r.rise <= 0.5 and r.overshoot <= 20.0 and r.settle <= 2.0
    assert r.max_tilt < 1e-3


def test_tilt_limit_and_rotor_range_under_saturating_commands():
    r = step_response((10.0, 0.0, 0.0), Q, duration=3.0, h=0.01)
    assert 29.0 < r.max_tilt <= 30.5  # tilt-limited at 30 deg, a little braking overshoot
    assert r.rotor.min() >= 0.0 and r.rotor.max() <= Q.omega_max * (1 + 1e-6)
    # A full reversal of the runner's largest command, on a vmax-bounded reference.
    seq = np.zeros((300, 3), np.float32)
    seq[:100, 0], seq[100:, 0] = 1.5, -1.5
    log = _fly(np.zeros(3), seq)
    rotor = np.asarray(log.rotor)
    assert rotor.min() >= 0.0 and rotor.max() <= Q.omega_max * (1 + 1e-6)
    xs = np.asarray(log.x)
    assert np.degrees(np.abs(xs[:, [6, 8]]).max()) < 15.0
    assert np.abs(xs[:, 4]).max() < 1e-2  # altitude held through the reversal


def _fly(pos: np.ndarray, acc_seq: np.ndarray):
    """Fly one quadrotor from hover at ``pos`` through ``acc_seq`` (300, 3), vmax = 2."""
    pos = jnp.asarray(pos, jnp.float32)
    zero = jnp.zeros(3, jnp.float32)
    x0 = full_state(pos, zero, jnp.zeros(6, jnp.float32))
    return fly_jit(x0, hover_state(pos, zero, Q), jnp.asarray(acc_seq), Q, 0.01, 2.0)[2]


def test_zero_command_hovers_closed_loop():
    pos = np.array([1.0, 2.0, 3.0])
    log = _fly(pos, np.zeros((300, 3), np.float32))  # 3 s
    assert np.abs(np.asarray(log.x[:, 0:6:2]) - pos).max() < 1e-4


@dataclasses.dataclass(frozen=True)
class ConstantAcceleration:
    """Outer-loop controller commanding one fixed acceleration to every agent."""

    acc: tuple[float, float, float] = (0.8, -0.5, 0.3)
    name = "constant"

    def init(self, params, state):
        return ()

    def step(self, params, state, carry):
        a = jnp.asarray(self.acc, state.pos.dtype)
        return jnp.broadcast_to(a, state.pos.shape), carry


def _point_mass_reference(pos, vel, acc, steps, dt=0.1, vmax=2.0):
    """The runner's point mass (semi-implicit Euler, speed bound) in NumPy: (B, S+1, n, 3)."""
    ps, vs = [pos], [vel]
    for _ in range(steps):
        vel = vel + dt * acc
        norm = np.linalg.norm(vel, axis=-1, keepdims=True)
        vel = np.where(norm > vmax, vel * vmax / np.maximum(norm, 1e-30), vel)
        pos = pos + dt * vel
        ps.append(pos)
        vs.append(vel)
    return np.stack(ps, axis=1), np.stack(vs, axis=1)


@pytest.fixture(scope="module")
def quad_run():
    """10 control steps (3 s) of 2 x 10 quadrotors under a constant command, in the runner."""
    cfg = RunConfig(scenario=ScenarioConfig(name="basic3d", agents=10), runs=2, time=3.0)
    scen = get_scenario("basic3d")
    plant = make_plant(PlantConfig(kind="quadrotor"), 3)
    dyn = make_dynamics(plant, scen, 1.25)
    ctrl = ConstantAcceleration()
    state = initial_state(cfg)
    traj = run_closed_loop(ctrl, (), state, dyn, cfg.control_steps)
    # The same jitted chunk again (no new compile), for the final FlockState.
    state = state.replace(plant=plant.init(state.pos, state.vel))
    final, _, outs = _run_chunk(ctrl, dyn, cfg.control_steps, (), state, ())
    return state, traj, final, outs


def test_quadrotor_tracks_point_mass_in_runner(quad_run):
    state, traj, _, _ = quad_run
    acc = np.asarray(ConstantAcceleration.acc, np.float32)  # |acc| = 1 m/s^2: v hits vmax
    pos, vel = _point_mass_reference(np.asarray(state.pos), np.asarray(state.vel), acc, 30)
    assert traj.pos.shape == pos.shape == (2, 31, 10, 3)
    # Tolerance over 3 s: most of it is the point mass's semi-implicit Euler lead
    # (a t dt / 2 = 0.15 m at 1 m/s^2), not the PID's tracking error.
    assert np.linalg.norm(traj.pos - pos, axis=-1).max() < 0.2
    assert np.linalg.norm(traj.vel - vel, axis=-1).max() < 0.2
    # The speed is not clipped, but the reference point mass keeps it near vmax = 2.
    speed = np.linalg.norm(traj.vel, axis=-1)
    assert speed.max() < 2.2 and np.abs(speed[:, -1] - 2.0).max() < 0.05


def test_runner_keeps_flock_state_consistent(quad_run):
    _, traj, final, (ps, vs, acc, _, _, finite) = quad_run
    assert np.asarray(finite).all()  # the runner's per-flock finite flags
    eta = 3
    assert ps.shape == vs.shape == (10, eta, 2, 10, 3)  # (K, eta, B, n, d)
    np.testing.assert_allclose(np.asarray(acc[:, 0, 0]), [ConstantAcceleration.acc] * 10)
    np.testing.assert_array_equal(np.asarray(ps[-1, -1]), np.asarray(final.pos))
    np.testing.assert_array_equal(np.asarray(vs[-1, -1]), np.asarray(final.vel))
    np.testing.assert_array_equal(traj.pos[:, -1], np.asarray(final.pos))
    ctrl = final.plant
    assert ctrl.att.shape == (2, 10, 6) and ctrl.rotor.shape == (2, 10, 4)
    assert np.all(np.asarray(ctrl.rotor) >= 0) and np.all(np.asarray(ctrl.rotor) <= Q.omega_max)
    assert np.degrees(np.abs(np.asarray(ctrl.att)[..., [0, 2]]).max()) < 10.0
    pos, _, att = split_state(full_state(final.pos, final.vel, ctrl.att))
    np.testing.assert_array_equal(np.asarray(pos), np.asarray(final.pos))
    np.testing.assert_array_equal(np.asarray(att), np.asarray(ctrl.att))


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["reynolds", "cmpc"])
def test_closed_loop_quadrotor_close_to_point_mass(controller):
    # Same initial states and controller, point mass vs quadrotor, 3 s.
    cfg = RunConfig(
        scenario=ScenarioConfig(name="basic3d", agents=10), runs=2, time=3.0, controller=controller
    )
    scen = get_scenario("basic3d")
    ctrl, params = make_controller(cfg, scen)
    state = initial_state(cfg)
    trajs = [
        run_closed_loop(
            ctrl, params, state, make_dynamics(make_plant(PlantConfig(kind=k), 3), scen, 1.25), 10
        )
        for k in ("point", "quadrotor")
    ]
    assert np.linalg.norm(trajs[0].pos - trajs[1].pos, axis=-1).max() < 0.3
    assert np.linalg.norm(trajs[0].vel - trajs[1].vel, axis=-1).max() < 0.3


def test_make_plant_and_point_mass_prediction():
    plant = make_plant(PlantConfig(kind="quadrotor", dt=0.05, eta=2, vmax=3.0), 3)
    assert isinstance(plant, Quadrotor) and plant.dim == 3 and plant.name == "quadrotor"
    assert hash(plant) == hash(
        make_plant(PlantConfig(kind="quadrotor", dt=0.05, eta=2, vmax=3.0), 3)
    )
    assert plant.h == pytest.approx(0.005)
    with pytest.raises(ConfigError, match="3D"):
        make_plant(PlantConfig(kind="quadrotor"), 2)
    with pytest.raises(ConfigError, match="unknown plant"):
        make_plant(PlantConfig(kind="blimp"), 3)
    with pytest.raises(ConfigError, match="substeps"):
        make_plant(PlantConfig(kind="quadrotor", quad=QuadrotorConfig(substeps=0)), 3)
    with pytest.raises(ConfigError, match="omega_max"):
        make_plant(PlantConfig(kind="quadrotor", quad=QuadrotorConfig(omega_max=200.0)), 3)
    pm = PointMass(dim=3, dt=0.05, eta=2, vmax=3.0, amax=1.5)
    rng = np.random.default_rng(1)
    pos, vel = jnp.asarray(rng.normal(size=(5, 3))), jnp.asarray(rng.normal(size=(5, 3)))
    acc = jnp.asarray(rng.normal(size=(4, 5, 3)))
    for got, want in zip(plant.predict(pos, vel, acc), pm.predict(pos, vel, acc), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_quadrotor_config_round_trips_and_overrides():
    import tomllib

    cfg = override(RunConfig(), {"plant.kind": "quadrotor", "plant.quad.att_p": "400"})
    assert cfg.plant.quad.att_p == 400.0
    back = from_dict(RunConfig, tomllib.loads(dumps_toml(cfg)))
    assert back == cfg
    assert math.isclose(4 * Q.b * Q.omega_max**2 / (Q.mass * Q.g), 2.0, rel_tol=0.02)
