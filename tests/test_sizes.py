"""The flock-size sweep: same seeded states as simulate, MPC skipped above its limit."""

from __future__ import annotations

import json

import pytest

from neuroflock.api import simulate
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError
from neuroflock.workflows.evaluate import ControllerSpec
from neuroflock.workflows.sizes import SweepLimits, size_sweep


def test_sweep_matches_simulate_and_skips_large_mpc(tmp_path):
    cfg = RunConfig(scenario=ScenarioConfig(name="basic", agents=30), runs=2, time=3.0, seed=0)
    specs = [ControllerSpec("reynolds"), ControllerSpec("cmpc")]
    rows = size_sweep(cfg, specs, [6, 8], tmp_path, limits=SweepLimits(mpc_max_agents=6, repeats=2))
    assert [(r["agents"], r["controller"]) for r in rows] == [
        (6, "reynolds"),
        (6, "cmpc"),
        (8, "reynolds"),
        (8, "cmpc"),
    ]
    assert "skipped" in rows[3] and "skipped" not in rows[1]
    direct = simulate(
        RunConfig(scenario=ScenarioConfig(name="basic", agents=8), runs=2, time=3.0, seed=0)
    ).summary()
    assert rows[2]["final_diameter_mean"] == pytest.approx(direct["final_diameter_mean"])
    assert rows[2]["step_ms"] > 0
    stored = json.loads((tmp_path / "sizes.json").read_text())
    assert stored["rows"] == rows
    assert "skipped" in (tmp_path / "sizes.md").read_text()
    # The log-log figure of ms per step against n: a PNG with one line per controller
    # that has a timed size, plus the O(n) guide.
    png = tmp_path / "sizes_ms.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sizes_figure_draws_each_timed_controller_on_log_axes(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    from neuroflock.workflows.sizes import sizes_figure

    drawn = {}
    monkeypatch.setattr(plt, "close", lambda fig: drawn.setdefault("fig", fig))
    rows = [
        {"agents": 30, "controller": "cmpc", "step_ms": 2.0},
        {"agents": 1000, "controller": "cmpc", "step_ms": 60.0},
        {"agents": 30, "controller": "dnc-a", "step_ms": 0.1},
        {"agents": 100000, "controller": "dnc-a", "step_ms": 400.0},
        {"agents": 100000, "controller": "cmpc", "skipped": "too big"},
    ]
    sizes_figure(rows, tmp_path / "s.png")
    ax = drawn["fig"].axes[0]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert set(lines) == {"cmpc", "dnc-a", "O(n) guide"}
    assert list(lines["cmpc"].get_xdata()) == [30, 1000]  # the skipped size leaves a gap


def test_sweep_rejects_tiny_flocks(tmp_path):
    with pytest.raises(ConfigError, match="at least 2 agents"):
        size_sweep(RunConfig(), [ControllerSpec("reynolds")], [1, 30], tmp_path)
