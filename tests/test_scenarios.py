"""Every registered scenario flies under every registered controller, and the scenario
registry and the user-module loader refuse what they cannot use with one clear error."""

from __future__ import annotations

import numpy as np
import pytest

from neuroflock.api import simulate
from neuroflock.controllers import controller_names
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError
from neuroflock.learning.features import feature_names, feature_size
from neuroflock.learning.modelio import save_model
from neuroflock.scenarios import (
    Scenario,
    get_scenario,
    load_scenario_module,
    register_scenario,
    scenario_names,
)
from test_dnc import make_model

AGENTS, STEPS = 7, 3


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenario-models")
    return lambda name: str(save_model(root / name, make_model("dnn", name)))


@pytest.mark.parametrize("controller", controller_names())
@pytest.mark.parametrize("scenario", scenario_names())
def test_every_scenario_flies_under_every_controller(scenario, controller, models):
    cfg = RunConfig(
        scenario=ScenarioConfig(name=scenario, agents=AGENTS, obstacles=2),
        controller=controller,
        runs=2,
        time=STEPS * 0.3,
        seed=5,
        model=models(scenario) if controller == "dnc" else "",
    )
    result = simulate(cfg)
    traj = result.trajectory
    scen = get_scenario(scenario)
    assert traj.pos.shape == (2, STEPS * 3 + 1, AGENTS, scen.dim)
    assert np.isfinite(traj.pos).all() and np.isfinite(traj.acc).all()
    assert np.linalg.norm(traj.acc, axis=-1).max() <= cfg.plant.amax * (1 + 1e-5)
    # The world the scenario's elements laid out is in the state, and only that.
    assert (traj.obstacles.shape[1] > 0) == scen.has_obstacles
    assert (traj.pred_pos.shape[2] > 0) == scen.has_predator
    summary = result.summary()
    assert summary["final_diameter_mean"] > 0
    assert summary["oc_count"] == 0 or scen.has_obstacles


def test_feature_layout_comes_from_the_elements():
    # basic: (p, v) x 6 slots; obstacles: (p, v, o) x 6 + g; predator: (p, v) x 6 + pred p, v.
    assert feature_size(get_scenario("basic")) == 24
    assert feature_size(get_scenario("basic3d")) == 36
    assert feature_size(get_scenario("obstacles")) == 38
    assert feature_size(get_scenario("predator")) == 28
    names = feature_names(get_scenario("obstacles"))
    assert names[:6] == ["s0.px", "s0.py", "s0.vx", "s0.vy", "s0.ox", "s0.oy"]
    assert names[-2:] == ["g.x", "g.y"]
    assert feature_names(get_scenario("predator"))[-4:] == [
        "pred.px",
        "pred.py",
        "pred.vx",
        "pred.vy",
    ]


def test_table_kind_follows_the_elements():
    assert get_scenario("obstacles").table_kind == "obstacles"
    assert get_scenario("predator").table_kind == "predator"
    assert get_scenario("collision3d").table_kind == "flocking"


def test_registry_refuses_conflicts_and_unknown_names():
    basic = get_scenario("basic")
    assert register_scenario(basic) is basic  # the same object again is a no-op
    with pytest.raises(ConfigError, match="registered twice"):
        register_scenario(Scenario("basic", 2, terms=("cohesion",)))
    with pytest.raises(ConfigError, match="dim must be 2 or 3"):
        register_scenario(Scenario("flat", 1, terms=("cohesion",)))
    with pytest.raises(ConfigError, match="no cost terms"):
        register_scenario(Scenario("idle", 2, terms=()))
    with pytest.raises(ConfigError, match=r"unknown scenario 'nope' \(known: basic, .*--scenario"):
        get_scenario("nope")


def test_user_module_errors_are_one_line(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario_module(str(tmp_path / "missing.py"))
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('boom')\n")
    with pytest.raises(ConfigError, match=r"broken.py' failed: RuntimeError: boom"):
        load_scenario_module(str(broken))
    with pytest.raises(ConfigError, match="cannot be imported"):
        load_scenario_module("no_such_module_anywhere")
