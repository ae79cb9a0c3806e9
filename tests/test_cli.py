"""The command line end to end: files produced, and one-line errors with status 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from neuroflock.commands.cli import main
from neuroflock.core.config import RunConfig, dumps_toml, load_config
from neuroflock.core.io import atomic_path, load_trajectory


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    rc = main(
        [
            "simulate",
            "predator",
            "--runs",
            "2",
            "--agents",
            "12",
            "--time",
            "6",
            "--seed",
            "5",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    return out


def test_simulate_writes_trajectories_metrics_and_config(sim_dir):
    metrics = json.loads((sim_dir / "metrics.json").read_text())
    required = [
        "scenario",
        "controller",
        "agents",
        "runs",
        "time",
        "control_steps",
        "final_diameter_mean",
        "final_diameter_sd",
        "final_vc_mean",
        "final_vc_sd",
        "ic_count",
        "ic_rate",
        "oc_count",
        "oc_rate",
        "pc_count",
        "pc_rate",
        "min_distance",
        "components_final_mean",
    ]
    assert set(required) <= set(metrics)
    assert metrics["scenario"] == "predator" and metrics["agents"] == 12
    assert metrics["control_steps"] == 20 and metrics["runs"] == 2
    traj, config = load_trajectory(sim_dir / "trajectories.npz")
    assert traj.pos.shape == (2, 61, 12, 2) and traj.pred_pos.shape == (2, 61, 1, 2)
    assert config["seed"] == 5 and config["scenario"]["name"] == "predator"
    # The saved config reproduces the run exactly.
    cfg = load_config(sim_dir / "config.toml")
    assert cfg.scenario.agents == 12 and cfg.time == 6.0
    assert not [p for p in sim_dir.iterdir() if p.name.startswith(".")]


def test_config_file_reproduces_run(sim_dir, tmp_path):
    out = tmp_path / "again"
    assert (
        main(
            [
                "simulate",
                "predator",
                "--config",
                str(sim_dir / "config.toml"),
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    a, _ = load_trajectory(sim_dir / "trajectories.npz")
    b, _ = load_trajectory(out / "trajectories.npz")
    np.testing.assert_array_equal(a.pos, b.pos)


def test_animate_gif(sim_dir, tmp_path):
    gif = tmp_path / "run.gif"
    assert main(["animate", str(sim_dir), "--run", "1", "--out", str(gif), "--quiet"]) == 0
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 21


def test_toml_round_trip():
    cfg = RunConfig(time=12.5, seed=9)
    path_text = dumps_toml(cfg)
    assert tomllib.loads(path_text)["time"] == 12.5


def _error(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) >= 1 and err[-1].startswith("neuroflock: error: ")
    assert "Traceback" not in "\n".join(err)
    return err[-1]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "nosuch"], "unknown scenario 'nosuch'"),
        (["simulate", "basic", "--controller", "nosuch"], "unknown controller 'nosuch'"),
        (["simulate", "basic", "--time", "0"], "time must be a positive number"),
        (["simulate", "basic", "--time", "-3"], "time must be a positive number"),
        (["simulate", "basic", "--dt", "0"], "plant.dt must be a positive number"),
        (["simulate", "basic", "--vmax", "-1"], "plant.vmax must be a positive number"),
        (["simulate", "basic", "--amax", "0"], "plant.amax must be a positive number"),
        (["simulate", "basic", "--agents", "1"], "at least 2"),
        (["simulate", "basic", "--set", "scenario.nope=1"], "unknown config key"),
        (["simulate", "basic", "--runs", "x"], "invalid int value"),
    ],
)
def test_bad_run_input_is_one_line_status_2(capsys, tmp_path, argv, needle):
    out = tmp_path / "out"
    line = _error(capsys, [*argv, "--out", str(out)])
    assert needle in line
    assert not out.exists()


def test_bad_files_are_one_line_status_2(capsys, tmp_path):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("time = [\n")
    line = _error(capsys, ["simulate", "basic", "--config", str(bad_toml), "--out", str(tmp_path)])
    assert "cannot read config" in line
    line = _error(
        capsys,
        ["simulate", "basic", "--config", str(tmp_path / "none.toml"), "--out", str(tmp_path)],
    )
    assert "not found" in line
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip file at all")
    line = _error(capsys, ["animate", str(corrupt), "--out", str(tmp_path / "a.gif")])
    assert "not a readable neuroflock trajectory" in line
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, meta=np.array('{"format": "something-else"}'), pos=np.zeros(3))
    line = _error(capsys, ["animate", str(foreign), "--out", str(tmp_path / "a.gif")])
    assert "not a readable" in line or "format" in line
    assert not (tmp_path / "a.gif").exists()


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "f.txt"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_console_script_exit_status(tmp_path):
    """The real process: one line on stderr, status 2, no traceback."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "neuroflock.commands.cli",
            "simulate",
            "basic",
            "--time",
            "-1",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "neuroflock: error: time must be a positive number, got -1.0"
    ]


def test_help_is_plain_text_and_lists_every_scenario_and_evaluation(capsys):
    """--help shows no reST markup, every registered scenario, and reproduce's --only names."""
    from neuroflock.scenarios import scenario_names

    assert main(["--help"]) == 0
    top = capsys.readouterr().out
    assert "``" not in top and ":mod:" not in top
    for cmd in ("simulate", "evaluate", "generate"):
        assert main([cmd, "--help"]) == 0
        text = " ".join(capsys.readouterr().out.split())
        assert all(name in text for name in scenario_names()), cmd
    assert main(["reproduce", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert all(k in text for k in ("collision_n35", "obstacles_m10", "fig5"))
