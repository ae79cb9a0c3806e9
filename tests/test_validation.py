"""Hostile input (#17): everything is checked before any work starts.

Each case is a command a hostile tester ran from an empty folder. Every one must end
with status 2 and exactly one line ``neuroflock: error: ...`` on stderr (no traceback,
no silently wrong result), and where the output path is at fault, before anything was
computed: the work functions are replaced by ones that fail the test if called.
"""

from __future__ import annotations

import os
import re
from collections import namedtuple
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import neuroflock.commands.cli as cli
import neuroflock.commands.common as common
import neuroflock.commands.evaluate as evaluate_cmd
import neuroflock.commands.learn as learn
import neuroflock.core.paths as paths
import neuroflock.workflows.train.replay as replay
from neuroflock.api import check_config, simulate
from neuroflock.commands.cli import main
from neuroflock.core import budget
from neuroflock.core.config import (
    MAX_WEIGHT,
    RecordConfig,
    RunConfig,
    ScenarioConfig,
    override,
    validate,
)
from neuroflock.core.errors import ConfigError
from neuroflock.learning import models
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import Normalizer, TrainedModel, save_model
from neuroflock.scenarios import get_scenario
from neuroflock.workflows.train.config import TrainConfig, check_train_config

TINY = ["--agents", "6", "--time", "1", "--quiet"]
"""A run small enough to compile and simulate in a second or two."""


def fails(capsys, argv: list[str], needle: str) -> str:
    """Run ``argv``: status 2, exactly one stderr line ``neuroflock: error:`` holding
    ``needle``, no traceback. Returns the line."""
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("neuroflock: error: "), lines
    assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def here(tmp_path, monkeypatch):
    """An empty working folder, as the tester's."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def no_work(monkeypatch):
    """Every command's work function fails the test if it is reached."""

    def forbidden(*args, **kwargs):
        raise AssertionError("the work started before the input was checked")

    for module, name in (
        (cli, "simulate"),
        (cli, "animate"),
        (evaluate_cmd, "evaluate"),
        (evaluate_cmd, "size_sweep"),
        (evaluate_cmd, "compare_plants"),
        (evaluate_cmd, "reproduce"),
        (replay, "fit"),
        (learn, "export_onnx"),
    ):
        monkeypatch.setattr(module, name, forbidden)


@pytest.fixture(scope="module")
def trajectory(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "basic", *TINY, "--out", str(out)]) == 0
    return out


def untrained_model(folder: Path) -> Path:
    """An untrained basic-scenario DNN over 5 neighbours, saved (no training needed)."""
    scen = get_scenario("basic")
    f, d = feature_size(scen), scen.dim
    spec = models.paper_spec("dnn", f, d, hidden=8, layers=1)
    meta = {
        "features": {"encoding": "relative", "neighbors": 5, "size": f},
        "scenario": {"name": "basic", "dim": d},
        "plant": {"dt": 0.1, "eta": 3, "vmax": 2.0, "amax": 1.5},
        "data": {"seeds": {"seed": 99, "runs": [0, 1]}},
        "training": {},
        "metrics": {},
    }
    ones = Normalizer(np.zeros(f, np.float32), np.ones(f, np.float32), 1e-3)
    out = Normalizer(np.zeros(d, np.float32), np.ones(d, np.float32), 1e-3)
    tensors = models.to_tensors(models.init_params(spec, 0))
    return save_model(folder, TrainedModel(spec, tensors, ones, out, meta))


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return untrained_model(tmp_path_factory.mktemp("model") / "dnn")


class TinyDataset:
    """What ``open_dataset`` returns, enough for ``train`` to reach its output check."""

    def __init__(self, runs: int = 4, k: int = 6, n: int = 8):
        rng = np.random.default_rng(0)
        self.features = rng.normal(size=(runs, k, n, 24)).astype(np.float32)
        self.labels = np.tanh(self.features[..., :2]).astype(np.float32)
        self.encoding = "relative"
        self.complete = True
        self.meta = {
            "config": {"scenario": {"name": "basic"}, "plant": {"amax": 1.5}},
            "seeds": {"seed": 0, "runs": list(range(runs))},
            "encoding": "relative",
            "neighbors": 5,
        }


# ------------------------------------------------------------------ output paths


def test_simulate_out_a_regular_file_is_refused_before_the_simulation(here, no_work, capsys):
    Path("F").write_text("mine")
    fails(capsys, ["simulate", "basic", *TINY, "--out", "F"], "'F' exists and is not a folder")
    assert Path("F").read_text() == "mine"


def test_simulate_out_below_a_regular_file_is_refused(here, no_work, capsys):
    Path("F").write_text("mine")
    fails(capsys, ["simulate", "basic", *TINY, "--out", "F/sub/out"], "'F' is not a folder")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_simulate_out_in_an_unwritable_folder_is_refused(here, no_work, capsys):
    ro = here / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        fails(capsys, ["simulate", "basic", *TINY, "--out", "ro/out"], "Permission denied")
        fails(capsys, ["simulate", "basic", *TINY, "--out", "ro"], "cannot write in --out")
    finally:
        ro.chmod(0o700)
    assert list(ro.iterdir()) == []


def test_unwritable_folders_are_refused_also_as_root(here, no_work, monkeypatch, capsys):
    """The same failures as chmod gives, raised by the OS calls (chmod does not bite root)."""
    real_mkdir = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.name == "locked":
            raise PermissionError(13, "Permission denied")
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    line = fails(capsys, ["simulate", "basic", *TINY, "--out", "a/locked"], "Permission denied")
    assert line.startswith("neuroflock: error: cannot create --out folder 'a/locked'")
    assert not Path("a").exists()  # the parent made on the way is removed again

    def mkstemp(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    # Only the checker's view of the module is replaced, not tempfile itself.
    monkeypatch.setattr(paths, "tempfile", SimpleNamespace(mkstemp=mkstemp))
    fails(capsys, ["simulate", "basic", *TINY, "--out", "w"], "cannot write in --out folder 'w'")
    assert not Path("w").exists()


def test_a_disk_that_fills_during_the_probe_is_refused(here, no_work, monkeypatch, capsys):
    def write(fd, data):
        raise OSError(28, "No space left on device")

    fake_os = SimpleNamespace(write=write, fsync=os.fsync, close=os.close, unlink=os.unlink)
    monkeypatch.setattr(paths, "os", fake_os)
    fails(capsys, ["simulate", "basic", *TINY, "--out", "o"], "No space left on device")
    assert not Path("o").exists()


def test_simulate_on_a_full_disk_is_refused_and_leaves_nothing(here, no_work, monkeypatch, capsys):
    usage = namedtuple("usage", "total used free")
    full = SimpleNamespace(disk_usage=lambda p: usage(10**9, 10**9 - 100, 100))
    monkeypatch.setattr(paths, "shutil", full)
    line = fails(capsys, ["simulate", "basic", *TINY, "--out", "new/out"], "not enough free space")
    assert "100 B are free" in line
    # The folders made for the probe are removed again.
    assert not Path("new").exists()


def test_evaluate_out_a_regular_file_is_refused(here, no_work, capsys):
    Path("F").write_text("")
    argv = ["evaluate", "basic", "--controllers", "reynolds", *TINY, "--out", "F"]
    fails(capsys, argv, "--out 'F' exists and is not a folder")


def test_evaluate_sizes_and_compare_plants_check_the_out_first(here, no_work, capsys):
    Path("F").write_text("")
    # --sizes takes the place of --agents (they are refused together).
    base = ["evaluate", "basic", "--controllers", "reynolds", *TINY[2:], "--out", "F"]
    fails(capsys, [*base, "--sizes", "6,8"], "exists and is not a folder")
    base3 = ["evaluate", "basic3d", "--controllers", "reynolds", *TINY, "--out", "F"]
    fails(capsys, [*base3, "--compare-plants"], "exists and is not a folder")


def test_train_out_a_regular_file_is_refused(here, no_work, monkeypatch, capsys):
    monkeypatch.setattr(replay, "open_dataset", lambda path: TinyDataset())
    Path("F").write_text("")
    argv = ["train", "DATA", "--out", "F", "--quiet"]
    fails(capsys, argv, "--out 'F' exists and is not a folder")


def test_animate_out_a_folder_or_below_a_file_is_refused(here, no_work, trajectory, capsys):
    Path("F").write_text("")
    Path("D.gif").mkdir()
    fails(capsys, ["animate", str(trajectory), "--out", "D.gif"], "is a folder, not a file")
    fails(capsys, ["animate", str(trajectory), "--out", "F/a.gif"], "'F' is not a folder")


def test_export_onnx_below_a_file_is_refused(here, no_work, model, capsys):
    Path("F").write_text("")
    fails(capsys, ["export", str(model), "--onnx", "F/m.onnx"], "'F' is not a folder")


def test_reproduce_out_a_regular_file_is_refused(here, no_work, capsys):
    Path("F").write_text("")
    fails(capsys, ["reproduce", "--only", "basic", "--out", "F"], "exists and is not a folder")


def test_generate_checks_for_data_py(here, capsys):
    """``check_generate`` (called by ``generate`` before its store exists)."""
    Path("F").write_text("")
    cfg = check_config(RunConfig(controller="cmpc", scenario=ScenarioConfig(agents=6), time=1.0))
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        common.check_generate(cfg, "F", chunk_runs=1)
    with pytest.raises(ConfigError, match="chunk-runs"):
        common.check_generate(cfg, "store", chunk_runs=0)
    small = override(cfg, {"scenario.agents": 4})
    with pytest.raises(ConfigError, match="at least 6"):
        common.check_generate(small, "store", chunk_runs=1)
    assert not Path("store").exists()
    assert common.check_generate(cfg, "store", chunk_runs=1) == Path("store")
    assert Path("store").is_dir() and list(Path("store").iterdir()) == []


def test_generate_negative_seed_leaves_no_store(here, capsys):
    fails(capsys, ["generate", "basic", *TINY, "--seed", "-1", "--out", "store"], "seed")
    assert not Path("store").exists()


@pytest.mark.parametrize(("k", "needle"), [(0, "at least 1 neighbour"), (50, "at least 51")])
def test_generate_neighbors_out_of_range_leaves_no_store(here, capsys, k, needle):
    argv = ["generate", "basic", *TINY, "--neighbors", str(k), "--out", "store"]
    fails(capsys, argv, needle)
    assert not Path("store").exists()


def test_check_output_file_and_dir_accept_good_paths(here):
    assert paths.check_output_file("a/b/c.gif", 10) == Path("a/b/c.gif")
    assert Path("a/b").is_dir() and list(Path("a/b").iterdir()) == []  # probe removed
    assert paths.check_output_dir("a", 10) == Path("a")  # an existing folder is fine


# ------------------------------------------------------------------ sizes


def test_huge_time_is_refused_for_memory(here, no_work, capsys):
    line = fails(capsys, ["simulate", "basic", "--time", "1e8", "--out", "o"], "of memory")
    assert "333333334 control steps" in line and "available" in line
    assert not Path("o").exists()
    # Beyond int32 control steps the count itself is refused.
    fails(capsys, ["simulate", "basic", "--time", "1e9", "--out", "o"], "control steps")


def test_a_billion_agents_is_refused_for_memory(here, no_work, capsys):
    fails(capsys, ["simulate", "basic", "--agents", "1000000000", "--out", "o"], "of memory")


def test_large_cmpc_warns_on_one_line(here, monkeypatch, capsys):
    monkeypatch.setattr(common.jax, "default_backend", lambda: "cpu")

    def stop(*args, **kwargs):
        raise ConfigError("stopped by the test")

    monkeypatch.setattr(cli, "simulate", stop)
    argv = ["simulate", "basic", "--agents", "20000", "--controller", "cmpc", "--quiet"]
    rc = main([*argv, "--out", "o"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 2
    assert lines[0].startswith("neuroflock: warning: cmpc, 1 run x 20000 agents")
    assert "minutes" in lines[0] or "hours" in lines[0]
    assert lines[1] == "neuroflock: error: stopped by the test"


def test_small_runs_do_not_warn():
    cfg = check_config(RunConfig(controller="cmpc", scenario=ScenarioConfig(agents=30)))
    assert budget.long_run_warning(budget.run_estimate(cfg, 2)) is None


@pytest.mark.parametrize("scenario", ["predator", "basic"])
def test_trajectory_estimate_counts_the_arrays(scenario):
    cfg = RunConfig(scenario=ScenarioConfig(name=scenario, agents=6), runs=2, time=1.0)
    traj = simulate(cfg).trajectory
    real = sum(getattr(traj, k).nbytes for k in ("pos", "vel", "acc", "pred_pos", "pred_vel"))
    est = budget.trajectory_bytes(cfg, 2)
    # Exact with a predator; without one its two arrays are counted anyway (upper bound).
    slack = 2 * cfg.runs * (cfg.control_steps * cfg.plant.eta + 1) * 2 * 4
    assert est == real if scenario == "predator" else real < est <= real + slack


@pytest.mark.parametrize(
    "record", [{"every": 3}, {"every": 2}, {"every": 7}, {"final_only": True}], ids=str
)
def test_trajectory_estimate_follows_the_record(record):
    cfg = RunConfig(
        scenario=ScenarioConfig(name="predator", agents=6),
        runs=2,
        time=1.0,
        record=RecordConfig(**record),
    )
    traj = simulate(cfg).trajectory
    real = sum(getattr(traj, k).nbytes for k in ("pos", "vel", "acc", "pred_pos", "pred_vel"))
    assert budget.trajectory_bytes(cfg, 2, written=True) == real
    # In memory the runner also holds every control step (the metrics read them).
    assert budget.trajectory_bytes(cfg, 2) >= real


def test_cmpc_estimate_follows_the_neighbour_lists():
    """The budget's copy of CMPC's list threshold and slots is CMPC's own, and above it
    the estimate grows about linearly (the lists), not as n^2 per iteration."""
    from neuroflock.controllers import mpc

    assert (budget.CMPC_LIST_FROM, budget.CMPC_LIST_SLOTS) == (mpc.SPARSE_FROM, mpc.PAIR_SLOTS)

    def cmpc(n: int) -> RunConfig:
        return RunConfig(controller="cmpc", scenario=ScenarioConfig(agents=n), runs=1)

    small, big = budget.step_seconds(cmpc(100)), budget.step_seconds(cmpc(1000))
    assert 0.02 < budget.step_seconds(cmpc(1000)) < 0.5  # measured 46-99 ms
    assert big / small < 30  # dense n^2 would be 100x
    assert budget.controller_bytes(cmpc(1000)) < budget.controller_bytes(cmpc(127)) * 20


def test_memory_check_refuses_above_what_is_available():
    assert (budget.available_memory() or 1) > 0
    cfg = RunConfig(scenario=ScenarioConfig(agents=100), runs=10)
    est = budget.run_estimate(cfg, 2)
    budget.check_memory(est, available=est.memory)
    with pytest.raises(ConfigError, match=r"more than the 1\.0 MB available"):
        budget.check_memory(est, available=10**6)


# ------------------------------------------------------------------ small flocks


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "basic", "--agents", "2"],
        ["simulate", "basic", "--agents", "3"],
        ["simulate", "basic", "--agents", "3", "--controller", "dmpc"],
        ["simulate", "basic", "--agents", "6", "--set", "reynolds.neighbors=50"],
        ["evaluate", "basic", "--agents", "3", "--controllers", "reynolds,dmpc", "--no-animation"],
    ],
)
def test_small_flocks_run(here, argv, capsys):
    assert main([*argv, "--time", "1", "--runs", "1", "--quiet", "--out", "o"]) == 0
    assert "Traceback" not in capsys.readouterr().err


def test_dnc_refuses_flocks_smaller_than_its_neighbourhood(here, model, capsys):
    argv = ["simulate", "basic", "--controller", "dnc", "--model", str(model), *TINY]
    line = fails(capsys, [*argv, "--agents", "4", "--out", "o"], "reads its 5 nearest")
    assert "at least 6 agents, got 4" in line
    assert not Path("o").exists()


# ------------------------------------------------------------------ values


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--seed", "-1"], "seed must be a non-negative integer, got -1"),
        (["--set", "first_run=-3"], "first_run must be a non-negative integer, got -3"),
        (["--set", "scenario.agents.x=5"], "'scenario.agents.x': 'scenario.agents' is a value"),
        (["--set", "scenario.box=-5"], "scenario.box must be positive, or 0 for automatic"),
        (["--set", "scenario.vel_high=inf"], "scenario.vel_high must be a finite number"),
        (["--set", "plant.quad.mass=nan"], "plant.quad.mass must be a finite number"),
        (["--set", "cmpc.omega=inf"], "cmpc.omega must be a finite number"),
        (["--set", "cmpc.decay=nan"], "cmpc.decay must be a finite number"),
        (["--set", "cmpc.decay=1.5"], "cmpc.decay must be in (0, 1]"),
        (["--set", "cmpc.decay=0"], "cmpc.decay must be in (0, 1]"),
        (["--set", "cmpc.step=inf"], "cmpc.step must be a finite number"),
        (["--set", "cmpc.step=0"], "cmpc.step must be positive"),
        (["--set", "dmpc.omega=1e30"], "dmpc.omega must be in [0, 1e+15]"),
        (["--set", "cmpc.lam=-1"], "cmpc.lam must be in [0, 1e+15]"),
        (["--set", "dmpc.r=0"], "dmpc.r must be at least 0.001"),
        (["--set", "runs=2.5"], "runs expects an integer, got '2.5'"),
        (["--set", "cmpc.warm_start=maybe"], "cmpc.warm_start expects true or false"),
        (["--model", "garbage/path"], "--model is only for controller dnc, not 'reynolds'"),
        (["--set", "record.every=0"], "record.every must be at least 1, got 0"),
        (["--set", "record.final_only=2"], "record.final_only expects true or false"),
        (["--obstacles", "1000000"], "scenario.obstacles must be at most 100, got 1,000,000"),
    ],
)
def test_bad_values_are_refused_by_name(here, no_work, extra, needle, capsys):
    fails(capsys, ["simulate", "basic", *TINY, *extra, "--out", "o"], needle)
    assert not Path("o").exists()


@pytest.mark.parametrize(
    ("out", "needle"),
    [
        ("a" * 300, "has a name of 300 characters: this file system takes 255"),
        ("a" * 250, "needs 6 more for its temporary or lock name"),
        ("/".join(["d" * 200] * 21), "is a path of"),
    ],
    ids=["300-char-name", "no-room-for-the-lock", "path-too-long"],
)
def test_too_long_out_names_are_refused_in_one_line(here, no_work, out, needle, capsys):
    fails(capsys, ["simulate", "basic", *TINY, "--out", out], needle)
    assert not any(here.iterdir())


def test_too_long_file_names_are_refused_in_one_line(here, no_work, trajectory, capsys):
    fails(
        capsys,
        ["animate", str(trajectory), "--out", "b" * 240 + ".gif"],
        "needs",
    )


def test_a_huge_obstacle_count_is_refused_before_any_work(here, no_work, capsys):
    fails(
        capsys,
        ["simulate", "obstacles", *TINY, "--obstacles", "1000000", "--out", "o"],
        "scenario.obstacles must be at most 100",
    )
    assert not Path("o").exists()


@pytest.mark.parametrize(
    ("toml", "needle"),
    [
        ("seed = true\n", "seed expects an integer, got True"),
        ('model = 3\ncontroller = "dnc"\n', "model expects a string, got 3"),
        ("time = inf\n", "time must be a finite number, got inf"),
        ("[cmpc]\nwarm_start = 1\n", "cmpc.warm_start expects true or false, got 1"),
        ('[scenario]\nagents = "30"\n', "scenario.agents expects an integer, got '30'"),
        ('model = "m"\n', "model is only used by controller dnc"),
    ],
)
def test_toml_values_are_not_coerced(here, no_work, toml, needle, capsys):
    Path("c.toml").write_text(toml)
    fails(capsys, ["simulate", "basic", "--config", "c.toml", "--out", "o"], needle)


def test_inf_is_allowed_where_documented():
    cfg = RunConfig()
    assert cfg.dmpc.r == float("inf")
    validate(cfg)
    assert validate(override(cfg, {"cmpc.r": "inf"})).cmpc.r == float("inf")
    # Text on the command line is parsed; booleans and integral floats keep working.
    cfg = override(cfg, {"cmpc.warm_start": "false", "runs": 3.0, "scenario.box": 0})
    assert cfg.cmpc.warm_start is False and cfg.runs == 3 and isinstance(cfg.runs, int)
    with pytest.raises(ConfigError, match="must be an integer"):
        validate(RunConfig(seed=True))
    assert MAX_WEIGHT >= 1e5  # the default penalty weight rho fits


def test_huge_but_finite_step_is_allowed(here, capsys):
    # A step beyond the acceleration ball lands every iterate on |a| = amax: allowed (the
    # bound keeps its direction, test_core), unlike an overflowing weight.
    cfg = override(RunConfig(controller="cmpc"), {"cmpc.step": "1e30"})
    assert check_config(cfg).cmpc.step == 1e30


def test_animate_fps_must_be_positive(here, no_work, trajectory, capsys):
    fails(capsys, ["animate", str(trajectory), "--fps", "0", "--out", "a.gif"], "--fps")
    fails(capsys, ["animate", str(trajectory), "--fps", "-3", "--out", "a.gif"], "--fps")


def test_reproduce_only_an_empty_list_is_refused(here, no_work, capsys):
    line = fails(capsys, ["reproduce", "--only", ",", "--out", "r"], "--only names no evaluation")
    assert "basic" in line and "fig5" in line
    fails(capsys, ["reproduce", "--only", "basic,nope", "--out", "r"], "unknown evaluation nope")
    assert not Path("r").exists()


def test_evaluate_checks_every_controller_before_simulating(here, no_work, capsys):
    argv = ["evaluate", "basic", "--controllers", "reynolds,dnc:BAD", *TINY, "--out", "ev"]
    fails(capsys, argv, "'BAD'")
    assert not Path("ev").exists()


def test_evaluate_checks_dnc_size_and_sizes_before_simulating(here, no_work, model, capsys):
    spec = f"reynolds,dnc:{model}"
    base = ["evaluate", "basic", "--controllers", spec, "--time", "1", "--out", "ev"]
    fails(capsys, [*base, "--sizes", "8,4"], "at least 6 agents, got 4")
    fails(capsys, [*base, "--agents", "6", "--sizes", ","], "--sizes")
    fails(capsys, [*base, "--model", str(model)], "--controllers dnc:MODEL")
    assert not Path("ev").exists()


def test_train_lr_inf_is_refused(here, no_work, monkeypatch, capsys):
    monkeypatch.setattr(replay, "open_dataset", lambda path: TinyDataset())
    fails(capsys, ["train", "DATA", "--lr", "inf", "--out", "m"], "lr must be a finite number")
    fails(capsys, ["train", "DATA", "--seed", "-1", "--out", "m"], "fit.seed must be >= 0, got -1")
    fails(capsys, ["train", "DATA", "--budget-minutes", "nan", "--out", "m"], "budget_minutes")
    assert not Path("m").exists()


def test_training_settings_are_type_checked_as_run_configs_are():
    """One type check for configs and training settings (#31): core.config's
    check_fields. The old check of TrainConfig let a fractional count through."""
    for bad, needle in (
        (dict(epochs=2.5), "epochs must be an integer, got 2.5"),
        (dict(batch=True), "batch must be an integer, got True"),
        (dict(lr=float("nan")), "lr must be a finite number, got nan"),
        (dict(lr="fast"), "lr must be a number, got 'fast'"),
        (dict(arch=3), "arch must be a string, got 3"),
        (dict(epochs=2**40), "epochs must be at most"),
    ):
        with pytest.raises(ConfigError, match=re.escape(needle)):
            check_train_config(TrainConfig(**bad))
    check_train_config(TrainConfig(budget_minutes=5))  # an integer is a number
