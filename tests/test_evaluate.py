"""Evaluation: identical initial states, metrics recomputable from stored files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from neuroflock.api import trajectory_metrics
from neuroflock.core.config import RunConfig, ScenarioConfig, from_dict
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import load_trajectory
from neuroflock.learning.modelio import save_model
from neuroflock.workflows.evaluate import (
    ControllerSpec,
    check_seeds,
    evaluate,
    parse_controllers,
)
from neuroflock.workflows.stats import bootstrap_mean, paired_difference
from test_dnc import make_model


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    cfg = RunConfig(scenario=ScenarioConfig(name="collision", agents=8), runs=3, time=3.0, seed=11)
    cfg = dataclasses.replace(cfg, dmpc=dataclasses.replace(cfg.dmpc, iterations=3, horizon=2))
    out = tmp_path_factory.mktemp("eval")
    return evaluate(cfg, parse_controllers("reynolds,dmpc"), out, animate_run=None)


def test_same_initial_states_and_recomputable_metrics(evaluation):
    out = evaluation.out
    trajs = {}
    for label in ("reynolds", "dmpc"):
        traj, config = load_trajectory(out / label / "trajectories.npz")
        trajs[label] = traj
        stored = json.loads((out / label / "metrics.json").read_text())
        again = trajectory_metrics(traj, from_dict(RunConfig, config)).summary()
        for key in ("final_diameter_mean", "final_vc_sd", "ic_count", "min_distance"):
            assert stored[key] == pytest.approx(again[key], rel=1e-12), key
        assert stored["step_ms"] > 0
    np.testing.assert_array_equal(trajs["reynolds"].pos[:, 0], trajs["dmpc"].pos[:, 0])
    np.testing.assert_array_equal(trajs["reynolds"].vel[:, 0], trajs["dmpc"].vel[:, 0])
    # The controllers differ, so the trajectories must too.
    assert not np.array_equal(trajs["reynolds"].pos[:, -1], trajs["dmpc"].pos[:, -1])


def test_tables_and_figures_written(evaluation):
    out = evaluation.out
    table = (out / "table.md").read_text()
    d = evaluation.rows["dmpc"]["final_diameter_mean"]
    assert f"{d:.4f}" in table and "| reynolds |" in table
    assert (out / "fig3_curves.png").stat().st_size > 0
    assert (out / "fig3_curves.svg").read_text().lstrip().startswith("<?xml")
    stats = json.loads((out / "stats.json").read_text())
    assert "reynolds - dmpc" in stats["paired"]
    lines = (out / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("controller,") and len(lines) == 3


def test_parse_controllers():
    specs = parse_controllers("cmpc, dnc:runs/m1,dnc:runs/m2")
    assert specs[1] == ControllerSpec("dnc", "runs/m1") and specs[2].label == "dnc-m2"
    for bad in ("dnc", "cmpc:x", "", "cmpc,cmpc"):
        with pytest.raises(ConfigError):
            parse_controllers(bad)


def test_training_seeds_are_refused(tmp_path):
    m = make_model("dnn")
    m.meta["data"] = {"seeds": {"seed": 1, "runs": [0, 1, 2]}}
    model = save_model(tmp_path / "m", m)
    spec = [ControllerSpec("dnc", str(model))]
    check_seeds(RunConfig(seed=1, runs=2, first_run=5), spec)  # disjoint runs: fine
    check_seeds(RunConfig(seed=0, runs=10), spec)  # other seed: fine
    with pytest.raises(ConfigError, match="were used to train"):
        check_seeds(RunConfig(seed=1, runs=2, first_run=1), spec)


def test_bootstrap_interval_covers_mean_and_pairs():
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 1.0, size=200)
    e = bootstrap_mean(x)
    assert e.lo < x.mean() < e.hi and e.hi - e.lo < 0.5
    assert bootstrap_mean(x) == e  # seeded
    d = paired_difference(x + 1.0, x)
    assert d.mean == pytest.approx(1.0) and d.hi - d.lo < 1e-9
    with pytest.raises(ValueError):
        paired_difference(x, x[:-1])


def test_compare_plants_fig5(tmp_path):
    from neuroflock.workflows.compare_plants import compare_plants

    cfg = RunConfig(scenario=ScenarioConfig(name="basic3d", agents=6), runs=2, time=3.0)
    comp = compare_plants(cfg, parse_controllers("reynolds"), tmp_path)
    dd = comp.delta_d["reynolds"]
    assert dd.shape == (11,) and dd[0] == 0.0  # same initial states: no difference at t = 0
    assert np.all(np.isfinite(dd)) and np.abs(dd).max() < 1.0  # the PID tracks closely
    t = comp.table["reynolds"]
    assert t["mean_abs_delta_d"] == pytest.approx(np.mean(np.abs(dd)))
    for key in ("mean_abs_delta_d", "mean_abs_delta_vc"):
        lo, hi = t[f"{key}_ci95"]
        assert 0.0 <= lo <= t[f"{key}_corrected"] <= hi
    assert "bias-corrected" in (tmp_path / "fig5.md").read_text()
    assert (tmp_path / "fig5.png").stat().st_size > 0 and (tmp_path / "fig5.md").exists()
