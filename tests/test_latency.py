"""Delay compensation (issue #42): ``[perturb] predict`` moves what a controller senses
late on to now; ``none`` keeps today's runs."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.api import simulate
from neuroflock.commands.cli import main
from neuroflock.controllers import make_controller
from neuroflock.controllers.disturbance import Compensated
from neuroflock.controllers.perturb import (
    Disturbed,
    Perturbation,
    Perturbed,
    base_key,
    sensing_levels,
)
from neuroflock.core.config import PerturbConfig, RunConfig, ScenarioConfig, run_identity
from neuroflock.core.errors import ConfigError
from neuroflock.envs import make_env
from neuroflock.plants import make_plant
from neuroflock.plants.point_mass import PointMass
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.simulation import LoopOptions, make_dynamics, run_closed_loop

CFG = RunConfig(scenario=ScenarioConfig(name="basic", agents=8), runs=2, time=3.0, seed=5)
"""10 control steps of 2 flocks of 8 agents."""
STEPS = CFG.control_steps
PLANT = PointMass(dt=CFG.plant.dt, eta=CFG.plant.eta, vmax=CFG.plant.vmax, amax=CFG.plant.amax)


@dataclass(frozen=True)
class Tap:
    """``inner`` (or no command at all), keeping as its carry the positions and
    velocities it was last shown, and the command it gave."""

    inner: Any = None
    name: str = "tap"

    def init(self, params, state):
        inner = () if self.inner is None else self.inner.init(params, state)
        return (inner, state.pos, state.vel)

    def step(self, params, state, carry):
        if self.inner is None:  # a command that varies with what it sees
            acc, inner = 0.8 * jnp.sin(3.0 * state.pos[..., ::-1]), ()
        else:
            acc, inner = self.inner.step(params, state, carry[0])
        return acc, (inner, state.pos, state.vel)


@dataclass(frozen=True)
class Still:
    """One command for every agent (none by default: constant motion), keeping as its
    carry the positions it was last shown."""

    push: float = 0.0
    name: str = "still"

    def init(self, params, state):
        return state.pos

    def step(self, params, state, carry):
        return jnp.full_like(state.pos, self.push), state.pos


def _run(controller, params, steps=STEPS, cfg=CFG):
    scen = get_scenario(cfg.scenario.name)
    dyn = make_dynamics(make_plant(cfg.plant, scen.dim), scen, cfg.scenario.predator_factor)
    return run_closed_loop(
        controller,
        params,
        initial_state(cfg),
        dyn,
        steps,
        options=LoopOptions(chunk=4),
        return_carry=True,
    )


def _params(inner=(), levels=None):
    levels = sensing_levels() if levels is None else jnp.asarray(levels, jnp.float32)
    key = jnp.asarray(base_key(0, CFG.seed, 1))
    return (inner, key, jnp.asarray(0, jnp.uint32), levels)


def _cfg(**perturb) -> RunConfig:
    return dataclasses.replace(CFG, perturb=PerturbConfig(**perturb))


def test_predict_none_keeps_todays_runs_and_identity():
    # The field at its default is left out of a run's identity: perturbed datasets,
    # sweep rows and reproduce stages written before it still match.
    old = run_identity(_cfg(delay=2, pos_noise=0.1))
    assert "predict" not in old["perturb"] and old["perturb"]["delay"] == 2
    new = run_identity(_cfg(delay=2, predict="constant_velocity"))
    assert new["perturb"]["predict"] == "constant_velocity"
    assert run_identity(_cfg(predict="none")) == run_identity(CFG)
    # predict none builds today's wrapper: no command history in its carry.
    ctrl, params = make_controller(_cfg(delay=2), get_scenario("basic"))
    assert isinstance(ctrl, Perturbed) and ctrl.p.predict == "none" and ctrl.p.plant is None
    assert ctrl.init(params, initial_state(CFG))[5] == ()
    # Without a delay there is nothing to predict: the run is the unpredicted one, to
    # the bit (its sensing noise drawn as before).
    noisy = _cfg(pos_noise=0.2, dropout=0.1)
    both = simulate(_cfg(pos_noise=0.2, dropout=0.1, predict="constant_velocity"))
    np.testing.assert_array_equal(both.trajectory.pos, simulate(noisy).trajectory.pos)


def _views_now(predict, k, push=0.0, steps=STEPS):
    """Every agent's last view ``(B, n, V+1, d)`` and the true state it was taken at."""
    p = Perturbation(delay=k, predict=predict, plant=PLANT, mode="views")
    traj, carry = _run(Perturbed(Still(push), p), _params(), steps=steps)
    now = traj.pos[:, (steps - 1) * CFG.plant.eta]  # the last control step's state
    return np.asarray(carry[0]).reshape(*now.shape[:2], -1, now.shape[-1]), now


def _gap(views, now):
    """Largest distance from a neighbour row of a view to the nearest agent now."""
    return np.linalg.norm(views[:, :, 1:, None] - now[:, None, None], axis=-1).min(-1).max()


@pytest.mark.parametrize(
    "predict", ["constant_velocity", "constant_acceleration", "relative_velocity"]
)
def test_a_neighbour_in_constant_motion_seen_late_is_predicted_to_now(predict):
    k = 3
    for steps in (STEPS, 2):  # 2 < k: the observation is the initial state, age 2
        views, now = _views_now(predict, k, steps=steps)
        np.testing.assert_allclose(views[:, :, 0], now, rtol=0, atol=1e-5)  # itself
        # Every neighbour row is some agent where it is now, to round-off.
        assert _gap(views, now) < 1e-5
    # Unpredicted, the same views are k steps behind (the check can fail).
    traj, carry = _run(Perturbed(Still(), Perturbation(delay=k, sensing=True)), _params())
    views = np.asarray(carry[0]).reshape(*now.shape[:2], -1, 2)
    now = traj.pos[:, (STEPS - 1) * CFG.plant.eta]
    assert np.abs(views[:, :, 0] - now).max() > 0.05 and _gap(views, now) > 0.05


@pytest.mark.parametrize("predict", ["constant_acceleration", "relative_velocity"])
def test_a_turn_the_whole_flock_makes_is_followed(predict):
    # Every agent accelerates alike and steadily: the last sensed change of velocity
    # and the observer's own commands both say how its neighbours moved since; a
    # constant-velocity guess misses by a T^2 / 2.
    views, now = _views_now(predict, 3, push=0.05)
    assert _gap(views, now) < 1e-5
    views, now = _views_now("constant_velocity", 3, push=0.05)
    assert _gap(views, now) > 0.01  # |a| 0.07 for 0.9 time units: a T^2 / 2 = 0.029


@pytest.mark.parametrize("mode", ["views", "broadcast"])
def test_own_state_is_rolled_forward_by_the_commands_it_issued(mode):
    p = Perturbation(delay=3, predict="constant_velocity", plant=PLANT, mode=mode)
    traj, carry = _run(Perturbed(Tap(), p), _params())
    now = traj.pos[:, (STEPS - 1) * CFG.plant.eta]
    seen = np.asarray(carry[0][1])
    own = seen.reshape(*now.shape[:2], -1, 2)[:, :, 0] if mode == "views" else seen
    np.testing.assert_allclose(own, now, rtol=0, atol=1e-5)


@pytest.fixture(scope="module")
def cmpc():
    cfg = dataclasses.replace(CFG, controller="cmpc")
    return make_controller(cfg, get_scenario("basic"))


def test_cmpc_broadcast_rolled_forward_is_the_true_state(cmpc):
    inner, params = cmpc
    steps = 6
    ahead = Perturbation(delay=2, predict="constant_velocity", plant=PLANT, mode="broadcast")
    traj, carry = _run(Perturbed(Tap(inner), ahead), _params(params), steps=steps)
    now = traj.pos[:, (steps - 1) * CFG.plant.eta]
    np.testing.assert_allclose(np.asarray(carry[0][1]), now, rtol=0, atol=1e-5)
    vel = np.asarray(carry[0][2])
    assert np.abs(vel).max() > 0.1  # it moved: the check is not trivially of a still flock
    # Unpredicted it reads the broadcast two steps old, visibly elsewhere.
    late = Perturbation(delay=2, mode="broadcast")
    _, old = _run(Perturbed(Tap(inner), late), _params(params), steps=steps)
    assert np.abs(np.asarray(old[0][1]) - now).max() > 1e-2


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--set", "perturb.predict=sideways"], "perturb.predict must be one of none, "),
        (["--set", "perturb.predict=1"], "perturb.predict"),
        (["--set", "perturb.observer=1.5"], "perturb.observer must be in [0, 1]"),
        (["--set", "perturb.observer=-0.1"], "perturb.observer must be in [0, 1]"),
    ],
)
def test_bad_predict_is_refused_on_one_line(tmp_path, capsys, args, needle):
    rc = main(["simulate", "basic", *args, "--quiet", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("neuroflock: error: "), err
    assert needle in err[0], err[0]


@pytest.mark.parametrize("gain", [0.5, 0.2])
def test_the_disturbance_observer_converges_on_a_constant_wind(gain):
    # After control step k the estimate has taken k residuals, each exactly the wind
    # (semi-implicit Euler, speeds under vmax): its error is (1 - gain)^k of the wind.
    c = CFG.plant
    observer = Compensated(Still(), gain, c.amax, c.vmax, c.control_dt)
    ctrl = Disturbed(observer, 0.0, c.amax, c.control_dt)
    traj, carry = _run(ctrl, _params(_params(), levels=[0.0, 0.3]))
    wind = np.asarray(carry[4])  # Disturbed's push this step: (B, n, d)
    est = np.asarray(carry[0][1])  # the observer's estimate
    err = np.linalg.norm(est - wind, axis=-1) / np.linalg.norm(wind, axis=-1)
    np.testing.assert_allclose(err, (1 - gain) ** (STEPS - 1), rtol=1e-3)
    assert np.linalg.norm(wind, axis=-1).min() == pytest.approx(0.3 * c.amax, rel=1e-5)
    # ... so the agents stop drifting: the last step's change of velocity is the residual
    # wind, (1 - gain)^(K-1) of what an uncompensated agent would get.
    dv = traj.vel[:, -1] - traj.vel[:, -1 - c.eta]
    want = (1 - gain) ** (STEPS - 1) * np.linalg.norm(wind, axis=-1) * c.control_dt
    np.testing.assert_allclose(np.linalg.norm(dv, axis=-1), want, rtol=2e-2, atol=1e-6)


def test_the_observer_at_zero_builds_no_wrapper():
    ctrl, _ = make_controller(_cfg(wind=0.3, observer=0.0), get_scenario("basic"))
    assert isinstance(ctrl, Disturbed) and not isinstance(ctrl.inner, Compensated)
    ctrl, _ = make_controller(_cfg(wind=0.3, observer=0.5), get_scenario("basic"))
    assert isinstance(ctrl.inner, Compensated) and ctrl.inner.gain == 0.5
    assert "observer" not in run_identity(_cfg(wind=0.3))["perturb"]


def test_predict_needs_the_point_mass_plant_and_a_simulation():
    quad = dataclasses.replace(
        _cfg(delay=2, predict="constant_velocity"),
        scenario=ScenarioConfig(name="basic3d", agents=4),
        plant=dataclasses.replace(CFG.plant, kind="quadrotor"),
    )
    with pytest.raises(ConfigError, match="point-mass plant only"):
        simulate(quad)
    with pytest.raises(ConfigError, match="not available in the environments"):
        make_env("basic", agents=4, perturb={"delay": 2, "predict": "constant_velocity"})


@pytest.mark.slow  # 30 s of eager feature building on two loaded cores
def test_dagger_reads_the_features_through_the_observer():
    from neuroflock.controllers.dnc import make_dnc
    from neuroflock.controllers.perturb import observed_features, unwrap
    from neuroflock.learning.modelio import load_model, shipped_models

    c = CFG.plant
    dnc, params = make_dnc(load_model(shipped_models()["basic-dnn"]), get_scenario("basic"), c.amax)
    state = initial_state(CFG)
    seen = Perturbed(dnc, Perturbation(delay=2, predict="constant_velocity", plant=PLANT))
    observed = Compensated(seen, 0.5, c.amax, c.vmax, c.control_dt)
    sp = _params(params)
    want = observed_features(seen, sp, state, seen.init(sp, state))
    got = observed_features(observed, sp, state, observed.init(sp, state))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert unwrap(observed, observed.init(sp, state))[0] is seen
