"""Hostile input and damaged files (issue #17): model folders, trajectory files, stale
temporary files and runs whose state goes non-finite.

Every damaged or hostile file must give a one-line FileFormatError (status 2 at the
CLI, no traceback), fast and before anything is sized from the file; a diverging run
must stop at the first non-finite control step and keep what came before it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import save

from neuroflock.api import simulate
from neuroflock.commands.cli import main
from neuroflock.controllers import base as controller_base
from neuroflock.controllers import make_controller
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.io import (
    TRAJECTORY_FORMAT,
    atomic_path,
    load_trajectory,
    save_trajectory,
    stale_temps,
    write_text,
)
from neuroflock.core.trajectory import Trajectory
from neuroflock.learning import features, modelio
from neuroflock.learning.modelio import META_FILE, WEIGHTS_FILE, load_model, save_model
from neuroflock.plants import make_plant
from neuroflock.scenarios import initial_state, scenario_of
from neuroflock.simulation import make_dynamics, run_closed_loop
from neuroflock.workflows.export import check_onnx, export_onnx
from test_dnc import make_model

# --- helpers ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    """A sound DNN model folder (untrained) for the basic scenario."""
    return save_model(tmp_path_factory.mktemp("hostile") / "dnn", make_model("dnn"))


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for name in (META_FILE, WEIGHTS_FILE):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


def _with_meta(saved: Path, dst: Path, mutate) -> Path:
    """A copy of ``saved`` whose model.json is ``mutate(doc)`` (in place) of the original."""
    _copy(saved, dst)
    doc = json.loads((saved / META_FILE).read_text())
    mutate(doc)
    (dst / META_FILE).write_text(json.dumps(doc))
    return dst


def _with_weights(saved: Path, dst: Path, raw: bytes) -> Path:
    """A copy of ``saved`` with weights ``raw`` and model.json's SHA-256 updated to them,
    so the weights parser (not the hash check) has to refuse them."""
    _copy(saved, dst)
    (dst / WEIGHTS_FILE).write_bytes(raw)
    doc = json.loads((dst / META_FILE).read_text())
    doc["weights_sha256"] = hashlib.sha256(raw).hexdigest()
    (dst / META_FILE).write_text(json.dumps(doc))
    return dst


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("neuroflock: error:"), err
    assert "\n" not in err and "Traceback" not in err, err
    return err


def _sim_args(model: Path, out: Path) -> list[str]:
    return [
        "simulate",
        "basic",
        "--controller",
        "dnc",
        "--model",
        str(model),
        "--agents",
        "8",
        "--time",
        "1",
        "--out",
        str(out),
        "--quiet",
    ]


# --- model.json ------------------------------------------------------------------------


def test_the_encodings_the_loader_accepts_are_the_encoders(saved):
    assert modelio.ENCODINGS == features.ENCODINGS
    assert load_model(saved).encoding in modelio.ENCODINGS


@pytest.mark.parametrize("depth", [100_000, 40])
def test_deeply_nested_json_is_a_file_format_error(saved, tmp_path, depth):
    dst = _copy(saved, tmp_path / "m")
    if depth > 1000:  # the C parser itself would recurse past Python's limit
        (dst / META_FILE).write_text("[" * depth + "]" * depth)
    else:  # parses, but a field nested 40 deep is refused too
        doc = json.loads((saved / META_FILE).read_text())
        doc["metrics"] = {"x": json.loads("[" * depth + "]" * depth)}
        (dst / META_FILE).write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match="nested deeper than 32") as info:
        load_model(dst)
    assert str(dst / META_FILE) in str(info.value)


def _set(path: str, value):
    """A mutation setting the dotted ``path`` of model.json to ``value``."""

    def mutate(doc):
        *parents, last = path.split(".")
        node = doc
        for p in parents:
            node = node[p]
        node[last] = value

    return mutate


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("features.encoding", "polar"),
        ("features.encoding", 3),
        ("features.neighbors", -1),
        ("features.size", 25),
        ("data.seeds", {"seed": "x", "runs": [0, 1]}),
        ("data.seeds", {"seed": 1, "runs": [0, "1"]}),
        ("data.seeds", {"seed": 1.5, "runs": []}),
        ("data.seeds", {"seed": True, "runs": [0]}),
        ("data.seeds", [{"seed": 1}]),
        ("data.seeds", "abc"),
        ("plant.amax", -1.5),
        ("plant.amax", float("nan")),
        ("plant.amax", float("inf")),
        ("plant.amax", "1.5"),
        ("plant.dt", 0),
        ("plant.eta", 0),
        ("plant.eta", 2.5),
        ("architecture.arch", "cnn"),
        ("architecture.hidden", 10**400),
        ("architecture.inputs", None),
        ("architecture.window", -1),
        ("scenario.dim", 4),
        ("normalizer.inputs.std", [0.0] * 24),
        ("normalizer.inputs.mean", [1e39] * 24),  # finite float64, inf as float32
        ("normalizer.outputs.mean", [0.0]),
        ("weights_sha256", 12),
    ],
)
def test_every_bad_field_is_refused_on_load_naming_file_and_field(saved, tmp_path, field, value):
    dst = _with_meta(saved, tmp_path / "m", _set(field, value))
    with pytest.raises(FileFormatError) as info:
        load_model(dst)
    msg = str(info.value)
    assert str(dst / META_FILE) in msg and "\n" not in msg
    # The field named is the one broken (or, for a list, one of its entries).
    assert f": {field}" in msg or f"unknown config key {field!r}" in msg, msg


def test_huge_architectures_fail_fast_before_allocating(saved, tmp_path):
    cases = {
        "layers": _set("architecture.layers", 3_000_000),
        "params": lambda d: d["architecture"].update(arch="lstm", hidden=4096, layers=64, window=4),
    }
    for name, mutate in cases.items():
        dst = _with_meta(saved, tmp_path / name, mutate)
        t0 = time.perf_counter()
        with pytest.raises(FileFormatError, match="architecture") as info:
            load_model(dst)
        assert time.perf_counter() - t0 < 2.0
        assert name != "params" or "parameters" in str(info.value)


def test_status_2_and_one_line_for_hostile_model_json(saved, tmp_path, capsys):
    dst = _copy(saved, tmp_path / "nested")
    (dst / META_FILE).write_text("[" * 100_000 + "]" * 100_000)
    assert main(_sim_args(dst, tmp_path / "out1")) == 2
    assert "nested deeper" in _one_line_error(capsys)
    dst = _with_meta(saved, tmp_path / "enc", _set("features.encoding", "polar"))
    assert main(_sim_args(dst, tmp_path / "out2")) == 2
    assert "features.encoding" in _one_line_error(capsys)
    assert not (tmp_path / "out1").exists() and not (tmp_path / "out2").exists()


def test_random_and_truncated_model_json_give_file_format_errors(saved, tmp_path):
    rng = np.random.default_rng(0)
    dst = _copy(saved, tmp_path / "m")
    good = (saved / META_FILE).read_bytes()
    blobs = [rng.bytes(int(n)) for n in rng.integers(0, 3000, size=20)]
    blobs += [good[: int(n)] for n in np.linspace(0, len(good.rstrip()) - 1, 12)]
    blobs += [b"\xff\xfe" + good, b'{"format": "neuroflock-model", "format_version": 1}', b"1e999"]
    for raw in blobs:
        (dst / META_FILE).write_bytes(raw)
        with pytest.raises(FileFormatError):
            load_model(dst)


def test_oversized_model_json_is_refused_without_reading_it_all(saved, tmp_path, monkeypatch):
    monkeypatch.setattr(modelio, "MAX_META_BYTES", 1000)
    with pytest.raises(FileFormatError, match="larger than 1,000 bytes"):
        load_model(saved)


# --- weights.safetensors -----------------------------------------------------------------


def test_random_and_truncated_weights_give_file_format_errors(saved, tmp_path):
    rng = np.random.default_rng(1)
    good = (saved / WEIGHTS_FILE).read_bytes()
    n = int.from_bytes(good[:8], "little")
    blobs = [rng.bytes(int(k)) for k in rng.integers(0, 4000, size=12)]
    blobs += [good[: int(k)] for k in (0, 5, 8, 8 + n // 2, 8 + n, len(good) - 4)]
    blobs += [
        (2**63).to_bytes(8, "little") + good[8:],  # header length beyond the file
        len(good).to_bytes(8, "little") + good[8:],
        n.to_bytes(8, "little") + rng.bytes(len(good) - 8),  # garbage header
        good[:8] + good[8 : 8 + n].replace(b"F32", b"F64") + good[8 + n :],
        good + b"\0\0\0\0",  # a buffer section longer than its tensors
    ]
    for i, raw in enumerate(blobs):
        dst = _with_weights(saved, tmp_path / f"w{i}", raw)
        with pytest.raises(FileFormatError) as info:
            load_model(dst)
        assert "\n" not in str(info.value)
    # Unchanged hash: replaced weights are caught by the SHA-256 before parsing.
    dst = _copy(saved, tmp_path / "swapped")
    (dst / WEIGHTS_FILE).write_bytes(rng.bytes(len(good)))
    with pytest.raises(FileFormatError, match=r"does not match model\.json"):
        load_model(dst)


def test_weights_must_be_float32_finite_and_exactly_the_architecture(saved, tmp_path):
    tensors = load_model(saved).tensors
    cases = {
        "not finite float32": {k: v.astype(np.float64) for k, v in tensors.items()},
        "not finite": {**tensors, "head.bias": np.array([np.nan, 0], np.float32)},
        "unexpected": {**tensors, "extra": np.zeros(1, np.float32)},
        "missing": {k: v for k, v in tensors.items() if k != "head.bias"},
        "has shape": {**tensors, "head.kernel": tensors["head.kernel"].T.copy()},
    }
    for i, (needle, ts) in enumerate(cases.items()):
        dst = _with_weights(saved, tmp_path / f"t{i}", save(ts))
        with pytest.raises(FileFormatError, match=needle):
            load_model(dst)


def test_oversized_weights_file_is_refused_before_reading(saved, tmp_path):
    good = (saved / WEIGHTS_FILE).read_bytes()
    raw = good + b"\0" * (modelio.MAX_HEADER_BYTES + 1)
    dst = _with_weights(saved, tmp_path / "big", raw)
    with pytest.raises(FileFormatError, match=r"does not fit its architecture: .* bytes"):
        load_model(dst)


# --- ONNX export of a bad amax -------------------------------------------------------------


@pytest.mark.parametrize("amax", [-1.5, float("nan"), float("inf"), 0.0])
def test_export_refuses_a_bad_amax_from_the_model_or_the_caller(tmp_path, amax):
    model = make_model("dnn")
    bad = dataclasses.replace(model, meta={**model.meta, "plant": {**model.meta["plant"]}})
    bad.meta["plant"]["amax"] = amax
    with pytest.raises(ConfigError, match=r"plant\.amax"):
        export_onnx(bad, tmp_path / "a.onnx")
    with pytest.raises(ConfigError, match="amax"):
        export_onnx(model, tmp_path / "b.onnx", amax=amax)
    with pytest.raises(ConfigError, match="amax"):  # the check cannot be fooled either
        check_onnx(model, tmp_path / "b.onnx", amax=amax)
    assert list(tmp_path.iterdir()) == []


def test_cli_export_of_a_model_with_negative_amax_is_status_2(saved, tmp_path, capsys):
    dst = _with_meta(saved, tmp_path / "m", _set("plant.amax", -1.5))
    onnx = tmp_path / "m.onnx"
    assert main(["export", str(dst), "--onnx", str(onnx)]) == 2
    assert "plant.amax" in _one_line_error(capsys)
    assert main(["export", str(saved), "--onnx", str(onnx), "--amax", "inf"]) == 2
    assert "amax" in _one_line_error(capsys)
    assert not onnx.exists()


# --- trajectory files ------------------------------------------------------------------------

B, K, ETA, N, D = 2, 2, 3, 4, 2


def _traj(**over) -> Trajectory:
    rng = np.random.default_rng(0)
    s1 = K * ETA + 1
    fields = {
        "pos": rng.normal(size=(B, s1, N, D)).astype(np.float32),
        "vel": rng.normal(size=(B, s1, N, D)).astype(np.float32),
        "acc": rng.normal(size=(B, K, N, D)).astype(np.float32),
        "pred_pos": np.zeros((B, s1, 1, D), np.float32),
        "pred_vel": np.zeros((B, s1, 1, D), np.float32),
        "obstacles": np.zeros((B, 0, 6)),
        "target": np.zeros((B, D)),
        "dt": 0.1,
        "eta": ETA,
    }
    return Trajectory(**{**fields, **over})


def _write_npz(
    path: Path, meta: dict | np.ndarray | None = None, drop: tuple = (), **arrays
) -> Path:
    """A trajectory-like npz: the good one's arrays and meta, overridden or dropped
    (``meta``: fields over the good metadata, or the raw array to store instead)."""
    t = _traj()
    good = {k: getattr(t, k) for k in ("pos", "vel", "acc", "pred_pos", "pred_vel")}
    good |= {"obstacles": t.obstacles, "target": t.target}
    doc = {"format": TRAJECTORY_FORMAT, "version": "0", "dt": 0.1, "eta": ETA, "config": {}}
    if isinstance(meta, np.ndarray):
        raw_meta = meta
    else:
        doc = {k: v for k, v in {**doc, **(meta or {})}.items() if k not in drop}
        raw_meta = np.array(json.dumps(doc))
    content = {"meta": raw_meta, **good, **arrays}
    np.savez(path, **{k: v for k, v in content.items() if k not in drop})
    return path


def test_trajectory_round_trip_keeps_the_nonfinite_marker(tmp_path):
    marker = {"step": K, "flocks": [1]}
    save_trajectory(tmp_path / "t.npz", _traj(nonfinite=marker), {"a": 1})
    back, config = load_trajectory(tmp_path / "t.npz")
    assert back.nonfinite == marker and config == {"a": 1}
    np.testing.assert_array_equal(back.pos, _traj().pos)
    save_trajectory(tmp_path / "u.npz", _traj(), {})
    assert load_trajectory(tmp_path / "u.npz")[0].nonfinite is None


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"meta": {"eta": "x"}}, "eta must be an integer"),
        ({"meta": {"eta": 2}}, "control steps of eta = 2"),
        ({"meta": {"eta": True}}, "eta must be an integer"),
        ({"drop": ("config",)}, "config must be an object"),
        ({"meta": {"config": [1, 2]}}, "config must be an object"),
        ({"meta": {"dt": 0}}, "dt must be"),
        ({"meta": {"dt": float("nan")}}, "dt must be"),
        ({"meta": {"nonfinite": {"step": 5, "flocks": [0]}}}, "nonfinite"),
        ({"meta": {"nonfinite": {"step": K, "flocks": [B]}}}, "nonfinite"),
        ({"drop": ("acc",)}, "no acc"),
        ({"acc": np.zeros((B, K + 1, N, D))}, "control steps"),
        ({"vel": np.zeros((B, 3, N, D))}, "array vel has shape"),
        ({"pred_vel": np.zeros((B, K * ETA + 1, 2, D))}, "array pred_vel"),
        ({"target": np.zeros((B, 3))}, "array target"),
        ({"obstacles": np.zeros((B, 2, 5))}, "array obstacles"),
        ({"pos": np.zeros((B, K * ETA + 1, N, D), np.int64)}, "dtype int64"),
        ({"pos": np.full((B, K * ETA + 1, N, D), np.nan)}, "non-finite"),
        ({"pos": np.array([{"x": 1}], dtype=object)}, "dtype object"),
        ({"meta": np.zeros(3)}, "metadata is not a string"),
    ],
)
def test_bad_trajectory_files_are_file_format_errors(tmp_path, kwargs, needle):
    path = _write_npz(tmp_path / "t.npz", **kwargs)
    with pytest.raises(FileFormatError, match=needle) as info:
        load_trajectory(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_random_and_truncated_trajectory_files(tmp_path, capsys):
    rng = np.random.default_rng(2)
    save_trajectory(tmp_path / "good.npz", _traj(), {})
    good = (tmp_path / "good.npz").read_bytes()
    blobs = [rng.bytes(int(n)) for n in rng.integers(0, 3000, size=15)]
    blobs += [good[: int(n)] for n in np.linspace(0, len(good) - 1, 15)]
    blobs += [b"PK\x03\x04" + rng.bytes(500), b"\x93NUMPY\x01\x00" + rng.bytes(200)]
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF
    blobs.append(bytes(flipped))
    bad = tmp_path / "bad.npz"
    for raw in blobs:
        bad.write_bytes(raw)
        with pytest.raises(FileFormatError):
            load_trajectory(bad)
    # The CLI: one line, status 2, no traceback, nothing drawn.
    assert main(["animate", str(bad), "--out", str(tmp_path / "a.gif"), "--quiet"]) == 2
    _one_line_error(capsys)
    assert not (tmp_path / "a.gif").exists()


# --- stale temporary files ---------------------------------------------------------------------


def test_a_killed_writer_s_temp_is_removed_by_the_next_writer(tmp_path):
    target = tmp_path / "trajectories.npz"
    code = (
        "import os, signal, sys\n"
        "from neuroflock.core.io import atomic_path\n"
        "with atomic_path(sys.argv[1]) as tmp:\n"
        "    tmp.write_bytes(b'half')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", code, str(target)], env=env, check=False)
    assert proc.returncode == -signal.SIGKILL
    left = [p.name for p in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith(".trajectories.npz.partial-"), left
    assert left[0].endswith(".tmp") and stale_temps(target) == [tmp_path / left[0]]
    legacy = tmp_path / ".trajectories.npz.ab1_cd2e.tmp"  # tempfile's name, older versions
    legacy.write_text("old")
    other = tmp_path / ".other.npz.partial-host-1-ab.tmp"  # another target's: not ours
    other.write_text("x")
    save_trajectory(target, _traj(), {})
    assert sorted(p.name for p in tmp_path.iterdir()) == [other.name, target.name]


def test_a_live_writer_s_temp_is_kept(tmp_path):
    target = tmp_path / "f.txt"
    with atomic_path(target) as outer:
        outer.write_text("outer")
        assert stale_temps(target) == []  # our own process is alive
        write_text(target, "inner")  # a second writer of the same target meanwhile
        assert outer.exists()
    assert target.read_text() == "outer" and [p.name for p in tmp_path.iterdir()] == ["f.txt"]


# --- non-finite state ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NanAt:
    """Zero accelerations; from control step ``at`` on, NaN in flock ``flock``."""

    at: int = 3
    flock: int = 1
    name: str = "nan-at"

    def init(self, params, state):
        return jnp.zeros((), jnp.int32)

    def step(self, params, state, carry):
        bad = (carry >= self.at) & (jnp.arange(state.batch)[:, None, None] == self.flock)
        return jnp.where(bad, jnp.nan, jnp.zeros_like(state.vel)), carry + 1


CFG = RunConfig(scenario=ScenarioConfig(agents=8), runs=3, time=3.0, controller="nan-at")


def _run(controller, cfg: RunConfig = CFG, chunk: int = 64, state=None) -> Trajectory:
    scen = scenario_of(cfg)
    dyn = make_dynamics(make_plant(cfg.plant, scen.dim), scen, 1.25)
    state = initial_state(cfg) if state is None else state
    return run_closed_loop(controller, (), state, dyn, cfg.control_steps, chunk=chunk)


@pytest.mark.parametrize("chunk", [2, 64])
def test_a_run_stops_at_the_first_nonfinite_control_step(chunk):
    done = []
    scen = scenario_of(CFG)
    dyn = make_dynamics(make_plant(CFG.plant, 2), scen, 1.25)
    traj = run_closed_loop(
        NanAt(), (), initial_state(CFG), dyn, CFG.control_steps, chunk=chunk, progress=done.append
    )
    assert traj.nonfinite == {"step": 3, "flocks": [1]}
    assert traj.acc.shape == (3, 3, 8, 2) and traj.pos.shape[1] == 3 * CFG.plant.eta + 1
    assert all(np.all(np.isfinite(a)) for a in (traj.pos, traj.vel, traj.acc, traj.pred_pos))
    assert sum(done) == 3
    # The kept part is the run itself: the same as a controller that never fails.
    ref = _run(NanAt(at=10**6))
    assert ref.nonfinite is None and ref.acc.shape[1] == CFG.control_steps
    np.testing.assert_array_equal(traj.pos, ref.pos[:, : traj.pos.shape[1]])


def test_divergence_from_finite_inputs_is_caught_too():
    """No NaN goes in: positions near the float32 limit overflow in the controller."""
    cfg = dataclasses.replace(CFG, controller="reynolds")
    scen = scenario_of(cfg)
    ctrl, params = make_controller(cfg, scen)
    state = initial_state(cfg)
    pos = np.asarray(state.pos).copy()
    pos[2] = np.sign(pos[2]) * 3e38  # finite, but differences overflow
    state = state.replace(pos=jnp.asarray(pos, jnp.float32))
    dyn = make_dynamics(make_plant(cfg.plant, 2), scen, 1.25)
    traj = run_closed_loop(ctrl, params, state, dyn, cfg.control_steps)
    assert traj.nonfinite == {"step": 0, "flocks": [2]}
    assert traj.acc.shape[1] == 0 and traj.pos.shape[1] == 1


@pytest.fixture
def nan_controller(monkeypatch):
    """Register ``nan-at`` (NaN in flock 1 from control step 3) for the test only."""
    monkeypatch.setitem(controller_base._REGISTRY, "nan-at", lambda cfg, scen: (NanAt(), ()))


def test_simulate_keeps_the_finite_part_and_the_cli_saves_it_then_exits_2(
    nan_controller, tmp_path, capsys
):
    result = simulate(CFG)
    assert result.nonfinite == {"step": 3, "flocks": [1]}
    assert result.summary()["nonfinite"] == result.nonfinite
    assert np.isfinite(result.summary()["final_diameter_mean"])  # over steps 0..2
    argv = ["simulate", "basic", "--controller", "nan-at", "--agents", "8", "--runs", "3"]
    out = tmp_path / "sim"
    assert main([*argv, "--time", "3", "--out", str(out), "--quiet"]) == 2
    err = _one_line_error(capsys)
    assert "control step 3 of 10" in err and "flock 1 " in err and str(out) in err
    traj, config = load_trajectory(out / "trajectories.npz")
    assert traj.nonfinite == {"step": 3, "flocks": [1]} and traj.acc.shape[1] == 3
    assert config["controller"] == "nan-at"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["nonfinite"] == {"step": 3, "flocks": [1]}
    assert (out / "config.toml").is_file()


def test_nonfinite_in_the_first_step_is_a_config_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(
        controller_base._REGISTRY, "nan-at", lambda cfg, scen: (NanAt(at=0, flock=0), ())
    )
    with pytest.raises(ConfigError, match=r"flock\(s\) 0 went non-finite .* first control step"):
        simulate(CFG)
    out = tmp_path / "sim"
    argv = ["simulate", "basic", "--controller", "nan-at", "--agents", "8", "--time", "3"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    assert "first control step" in _one_line_error(capsys)


def test_numpy_policy_refuses_what_load_model_refuses(saved, tmp_path):
    """The standalone NumPy loader (deployment) refuses hostile files with
    FileFormatError too: random weights, a bad amax, a NaN normaliser, deep nesting."""
    from neuroflock.learning.numpy_infer import NumpyPolicy

    assert NumpyPolicy.load(saved).amax > 0
    rng = np.random.default_rng(3)
    good = (saved / WEIGHTS_FILE).read_bytes()
    cases = [
        _with_weights(saved, tmp_path / "random", rng.bytes(len(good))),
        _with_weights(saved, tmp_path / "long", (2**63).to_bytes(8, "little") + good[8:]),
        _with_meta(saved, tmp_path / "amax", lambda d: d["plant"].update(amax=-1.5)),
        _with_meta(saved, tmp_path / "nan", lambda d: d["plant"].update(amax=float("nan"))),
        _with_meta(
            saved,
            tmp_path / "norm",
            lambda d: d["normalizer"]["inputs"]["std"].__setitem__(0, 0.0),
        ),
        _with_meta(saved, tmp_path / "enc", lambda d: d["features"].update(encoding="polar")),
    ]
    deep = _copy(saved, tmp_path / "deep")
    (deep / META_FILE).write_text("[" * 100_000 + "]" * 100_000)
    cases.append(deep)
    for folder in cases:
        with pytest.raises(FileFormatError) as info:
            NumpyPolicy.load(folder)
        assert "\n" not in str(info.value), folder.name


def test_a_model_path_one_level_off_names_the_folder_to_use(saved, tmp_path):
    """Too high (a folder of models), too low (a file or subfolder of one): the error
    names the model folder meant."""
    models = tmp_path / "models"
    one = _copy(saved, models / "basic-dnn")
    (one / "dagger").mkdir()
    cases = {
        models: "use one of",
        one / META_FILE: "use its folder",
        one / "dagger": "use the model folder",
    }
    for path, hint in cases.items():
        with pytest.raises(FileFormatError, match="not a model folder") as info:
            load_model(path)
        assert hint in str(info.value) and str(one) in str(info.value)
