"""A scenario of one's own, in a file outside the package (``examples/spacing.py``: a
cost term with no hand gradient and a metric of its own), flies through the CLI's
simulate, generate and train, and the trained DNC flies it, without edits to neuroflock."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from neuroflock.commands.cli import main
from neuroflock.core.config import load_config
from neuroflock.scenarios import base

EXAMPLE = str(Path(__file__).resolve().parents[1] / "examples" / "spacing.py")
SMALL = ["--agents", "6", "--runs", "2", "--time", "1.5", "--seed", "3", "--quiet"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    out = tmp_path_factory.mktemp("spacing") / "data"
    args = ["generate", "spacing", "--scenario-module", EXAMPLE, *SMALL, "--chunk-runs", "1"]
    assert main([*args, "--out", str(out)]) == 0
    return out


def test_simulate_reports_the_scenario_metrics(tmp_path):
    for controller in ("cmpc", "dmpc"):
        out = tmp_path / controller
        args = ["simulate", "spacing", "--scenario-module", EXAMPLE, "--controller", controller]
        assert main([*args, *SMALL, "--out", str(out)]) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["scenario"] == "spacing"
        assert metrics["nn_distance_mean"] > 0 and metrics["spacing_error"] >= 0
        # The saved config names the module, so it reproduces the run by itself.
        assert load_config(out / "config.toml").scenario.module == EXAMPLE


def test_generate_then_train_then_fly_the_dnc(store, tmp_path, capsys):
    model = tmp_path / "model"
    args = ["train", str(store), "--scenario-module", EXAMPLE, "--epochs", "1"]
    assert main([*args, "--hidden", "8", "--layers", "1", "--out", str(model)]) == 0
    meta = json.loads((model / "model.json").read_text())
    assert meta["scenario"]["name"] == "spacing"
    out = tmp_path / "dnc"
    args = ["simulate", "spacing", "--scenario-module", EXAMPLE, "--controller", "dnc"]
    assert main([*args, "--model", str(model), *SMALL, "--seed", "0", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["controller"] == "dnc"


def test_train_names_the_missing_module(store, tmp_path, capsys, monkeypatch):
    # A fresh registry (another process) that was not told where the scenario lives.
    monkeypatch.delitem(base._REGISTRY, "spacing")
    monkeypatch.setattr(base, "_LOADED", {})
    # Plain training reads only stored features; DAgger must fly the scenario.
    args = ["train", str(store), "--epochs", "1", "--dagger", "1", "--out", str(tmp_path / "m")]
    assert main(args) == 2
    assert not (tmp_path / "m").exists()  # refused before any work
    err = capsys.readouterr().err.strip()
    assert err.startswith("neuroflock: error: the dataset's scenario 'spacing' is not registered")
    assert "--scenario-module" in err and "\n" not in err
