"""The dnc controller: closed loop within amax, save/load, ONNX and NumPy equal to JAX,
stateful LSTM equal to its windowed training pass, clear errors for bad models, CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import require
from model_files import run_without_jax
from neuroflock.commands.cli import main
from neuroflock.controllers.dnc import compile_step, make_dnc
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.learning import models
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import (
    META_FILE,
    WEIGHTS_FILE,
    Normalizer,
    TrainedModel,
    load_model,
    save_model,
)
from neuroflock.learning.numpy_infer import NumpyPolicy
from neuroflock.learning.numpy_infer import encode as np_encode
from neuroflock.plants import make_plant
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.simulation import make_dynamics, world_step

AMAX = 1.5
WINDOW = 4


def make_model(arch: str, scenario: str = "basic", seed: int = 0, y_std: float = 4.0):
    """An untrained model with non-trivial normalisers (outputs often exceed amax)."""
    scen = get_scenario(scenario)
    f, d = feature_size(scen), scen.dim
    spec = models.paper_spec(arch, f, d, window=WINDOW)
    rng = np.random.default_rng(seed)
    x_norm = Normalizer(
        rng.normal(size=f).astype(np.float32), (1 + 3 * rng.random(f)).astype(np.float32), 1e-3
    )
    y_norm = Normalizer(np.full(d, 0.1, np.float32), np.full(d, y_std, np.float32), 1e-3)
    meta = {
        "features": {"encoding": "relative", "neighbors": 5, "size": f},
        "scenario": {"name": scenario, "dim": d},
        "plant": {"dt": 0.1, "eta": 3, "vmax": 2.0, "amax": AMAX},
        "data": {"seeds": {"seed": 99, "runs": [0, 1]}},
        "training": {},
        "metrics": {},
    }
    tensors = models.to_tensors(models.init_params(spec, seed))
    return TrainedModel(spec, tensors, x_norm, y_norm, meta)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """Model folders of an untrained DNN and LSTM for the basic scenario."""
    root = tmp_path_factory.mktemp("models")
    return {arch: save_model(root / arch, make_model(arch)) for arch in ("dnn", "lstm")}


def closed_loop_states(agents: int = 12, flocks: int = 2, steps: int = WINDOW, arch="dnn"):
    """States visited by the DNC in the closed loop, with its accelerations and carries."""
    model = make_model(arch)
    scen = get_scenario("basic")
    cfg = RunConfig(scenario=ScenarioConfig(agents=agents), runs=flocks, seed=7)
    ctrl, params = make_dnc(model, scen, AMAX)
    dyn = make_dynamics(make_plant(cfg.plant, 2), scen, 1.25)
    step = jax.jit(ctrl.step)
    advance = jax.jit(lambda s, a: world_step(dyn, s, a)[0])
    state, carry = initial_state(cfg), ctrl.init(params, initial_state(cfg))
    out = []
    for _ in range(steps):
        acc, new_carry = step(params, state, carry)
        out.append((state, carry, acc, new_carry))
        state, carry = advance(state, acc), new_carry
    return model, ctrl, params, out


@pytest.mark.parametrize("arch", ["dnn", "lstm"])
def test_onnx_and_numpy_equal_jax(arch, tmp_path):
    ort = require("onnxruntime")
    from neuroflock.workflows.export import export_onnx

    model, ctrl, _, visited = closed_loop_states(arch=arch)
    path = export_onnx(model, tmp_path / "step.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    policy = NumpyPolicy.from_trained(model)
    for b in range(2):  # each flock on its own, as one agent group per call
        np_carry = onnx_carry = policy.init_carry(12)
        for state, _, acc, carry in visited:
            feats = np.asarray(ctrl.features(state))[b]
            own = np_encode(np.asarray(state.pos[b]), np.asarray(state.vel[b]))
            np.testing.assert_allclose(own, feats, atol=1e-5)
            a_np, np_carry = policy.step(feats, np_carry)
            feeds = {"features": feats}
            if arch == "lstm":
                feeds["h"], feeds["c"] = onnx_carry
            out = sess.run(None, feeds)
            onnx_carry = tuple(out[1:])
            want = np.asarray(acc)[b]
            np.testing.assert_allclose(a_np, want, atol=1e-5)
            np.testing.assert_allclose(out[0], want, atol=1e-5)
            for got_np, got_onnx, ref in zip(np_carry, onnx_carry, carry, strict=True):
                np.testing.assert_allclose(got_np, np.asarray(ref)[b], atol=1e-5)
                np.testing.assert_allclose(got_onnx, np.asarray(ref)[b], atol=1e-5)


@pytest.mark.parametrize("arch", ["dnn", "lstm"])
def test_compiled_step_with_built_in_weights_equals_the_step(arch):
    """compile_step: the same actions and carries as ctrl.step; other shapes refused."""
    _, ctrl, params, visited = closed_loop_states(arch=arch)
    step = compile_step(ctrl, params, visited[0][0])
    for state, carry, acc, new_carry in visited:
        got, got_carry = step(state, carry)
        np.testing.assert_allclose(np.asarray(got), np.asarray(acc), atol=1e-6)
        for g, w in zip(got_carry, new_carry, strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-6)
    other = initial_state(RunConfig(scenario=ScenarioConfig(agents=13), runs=2))
    with pytest.raises(TypeError):
        step(other, ctrl.init(params, other))


def test_lstm_stateful_execution_equals_the_windowed_training_pass():
    model, ctrl, params, visited = closed_loop_states(arch="lstm")
    feats = jnp.stack([ctrl.features(s) for s, *_ in visited], axis=2)  # (B, n, W, F)
    xn = (feats - params["x_mean"]) / params["x_std"]
    ys = jax.jit(lambda p, x: models.apply_lstm(model.spec, p, x))(params["net"], xn)
    acc = ys * params["y_std"] + params["y_mean"]
    norm = jnp.linalg.norm(acc, axis=-1, keepdims=True)
    acc = jnp.where(norm > AMAX, acc * AMAX / norm, acc)
    for k, (*_, a, _) in enumerate(visited):
        np.testing.assert_allclose(np.asarray(acc[:, :, k]), np.asarray(a), atol=1e-5)
    h, c = visited[-1][3]
    assert h.shape == c.shape == (2, 12, 2, 34)


@pytest.mark.parametrize("arch", ["dnn", "lstm"])
def test_save_then_load_gives_identical_outputs(arch, saved):
    original = make_model(arch)
    loaded = load_model(saved[arch])
    assert loaded.spec == original.spec and loaded.meta["scenario"]["name"] == "basic"
    scen = get_scenario("basic")
    state = initial_state(RunConfig(scenario=ScenarioConfig(agents=9), runs=2, seed=3))
    results = []
    for m in (original, loaded):
        ctrl, params = make_dnc(m, scen, AMAX)
        step = jax.jit(ctrl.step)
        carry, outs = ctrl.init(params, state), []
        for _ in range(3):
            acc, carry = step(params, state, carry)
            outs.append(np.asarray(acc))
        results.append(outs)
    for a, b in zip(*results, strict=True):
        assert np.array_equal(a, b)


def test_dnc_flies_the_closed_loop_within_amax(saved, tmp_path):
    """``neuroflock simulate basic --controller dnc --model MODEL``, accelerations <= amax."""
    from neuroflock.core.io import load_trajectory

    args = ["simulate", "basic", "--controller", "dnc", "--model", str(saved["dnn"])]
    args += ["--agents", "10", "--runs", "2", "--time", "3", "--seed", "1"]
    assert main([*args, "--out", str(tmp_path), "--quiet"]) == 0
    traj, config = load_trajectory(tmp_path / "trajectories.npz")
    assert config["controller"] == "dnc" and config["model"] == str(saved["dnn"])
    acc = traj.acc
    assert acc.shape == (2, 10, 10, 2)
    assert np.max(np.linalg.norm(acc, axis=-1)) <= AMAX * (1 + 1e-6)
    assert np.all(np.isfinite(traj.pos)) and np.ptp(traj.pos[:, -1]) > 0
    # The controller bounds its own output too, and the bound is active here.
    model = load_model(saved["dnn"])
    ctrl, params = make_dnc(model, get_scenario("basic"), AMAX)
    cfg = RunConfig(scenario=ScenarioConfig(agents=10), runs=2, seed=1)
    state = initial_state(cfg)
    x = (ctrl.features(state) - params["x_mean"]) / params["x_std"]
    raw = models.apply_dnn(model.spec, params["net"], x) * params["y_std"] + params["y_mean"]
    assert np.max(np.linalg.norm(np.asarray(raw), axis=-1)) > AMAX
    acc0, _ = ctrl.step(params, state, ())
    assert np.max(np.linalg.norm(np.asarray(acc0), axis=-1)) <= AMAX * (1 + 1e-6)
    np.testing.assert_allclose(acc[:, 0], np.asarray(acc0), atol=1e-6)


def test_controller_is_hashable_static_config():
    model = make_model("lstm")
    a, pa = make_dnc(model, get_scenario("basic"), AMAX)
    b, _ = make_dnc(model, get_scenario("basic"), AMAX)
    assert hash(a) == hash(b) and a == b
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(pa))


@pytest.mark.parametrize("arch", ["dnn", "lstm"])
def test_ensemble_applies_the_bounded_mean_of_its_members(arch, tmp_path):
    # Two members of one architecture (different weights, y_std 0.3 so the bound is off):
    # the ensemble's step is the mean of the members' own steps, carries per member.
    from neuroflock.controllers import make_controller

    a, b = make_model(arch, seed=1, y_std=0.3), make_model(arch, seed=2, y_std=0.3)
    folders = [str(save_model(tmp_path / n, m)) for n, m in (("a", a), ("b", b))]
    cfg = RunConfig(
        scenario=ScenarioConfig(agents=10),
        runs=2,
        seed=1,
        controller="dnc",
        model="+".join(folders),
    )
    ctrl, params = make_controller(cfg, get_scenario("basic"))
    assert ctrl.members == 2
    state = initial_state(cfg)
    carry = ctrl.init(params, state)
    parts = [make_dnc(m, get_scenario("basic"), AMAX) for m in (a, b)]
    carries = [c.init(p, state) for c, p in parts]
    step = jax.jit(ctrl.step)
    for _ in range(3):  # the LSTM's carries move on per member
        acc, carry = step(params, state, carry)
        outs = [c.step(p, state, k) for (c, p), k in zip(parts, carries, strict=True)]
        carries = [o[1] for o in outs]
        want = (np.asarray(outs[0][0]) + np.asarray(outs[1][0])) / 2
        np.testing.assert_allclose(np.asarray(acc), want, atol=1e-5)
        assert np.max(np.abs(np.asarray(outs[0][0]) - want)) > 1e-3  # members differ
    # A member of another architecture, and an empty member: one-line errors.
    other = "lstm" if arch == "dnn" else "dnn"
    odd = str(save_model(tmp_path / "odd", make_model(other)))
    with pytest.raises(ConfigError, match="ensemble members differ"):
        make_controller(
            dataclasses.replace(cfg, model=f"{folders[0]}+{odd}"), get_scenario("basic")
        )
    with pytest.raises(ConfigError, match="empty member"):
        make_controller(dataclasses.replace(cfg, model=f"{folders[0]}+"), get_scenario("basic"))


def test_ensemble_label_and_training_runs_cover_every_member(tmp_path):
    from neuroflock.workflows.evaluate import ControllerSpec, training_runs

    a = make_model("dnn", seed=1)
    b = make_model("dnn", seed=2)
    b.meta["data"]["seeds"] = {"seed": 98, "runs": [5]}
    pa, pb = save_model(tmp_path / "s0" / "model", a), save_model(tmp_path / "s1", b)
    spec = ControllerSpec("dnc", f"{pa}+{pb}")
    assert spec.label == "dnc-s0+s1"
    assert training_runs(spec.model) == {(99, 0), (99, 1), (98, 5)}


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("neuroflock: error:") and "\n" not in err, err
    return err


def test_corrupt_or_foreign_models_give_one_line_errors(saved, tmp_path):
    def broken(name: str) -> Path:
        dst = tmp_path / name
        dst.mkdir()
        for f in (META_FILE, WEIGHTS_FILE):
            (dst / f).write_bytes((saved["dnn"] / f).read_bytes())
        return dst

    cases = {}
    cases["not a model folder"] = tmp_path / "missing"
    bad = broken("json")
    (bad / META_FILE).write_text("{not json")
    cases["not readable JSON"] = bad
    bad = broken("format")
    doc = json.loads((bad / META_FILE).read_text())
    (bad / META_FILE).write_text(json.dumps({**doc, "format": "something-else"}))
    cases["expected 'neuroflock-model'"] = bad
    bad = broken("version")
    (bad / META_FILE).write_text(json.dumps({**doc, "format_version": 99}))
    cases["format version"] = bad
    bad = broken("flipped")
    raw = bytearray((bad / WEIGHTS_FILE).read_bytes())
    raw[-5] ^= 0xFF
    (bad / WEIGHTS_FILE).write_bytes(bytes(raw))
    cases["does not match model.json"] = bad
    bad = broken("arch")
    arch = {**doc["architecture"], "hidden": 65}
    (bad / META_FILE).write_text(json.dumps({**doc, "architecture": arch}))
    cases["does not fit its architecture"] = bad
    bad = broken("truncated")
    (bad / WEIGHTS_FILE).write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{")
    import hashlib

    sha = hashlib.sha256((bad / WEIGHTS_FILE).read_bytes()).hexdigest()
    (bad / META_FILE).write_text(json.dumps({**doc, "weights_sha256": sha}))
    cases["unreadable"] = bad
    for message, path in cases.items():
        with pytest.raises(FileFormatError, match=message) as info:
            load_model(path)
        assert "\n" not in str(info.value)
        with pytest.raises(FileFormatError):  # the deployment loader checks as much
            NumpyPolicy.load(path)


def test_cli_rejects_bad_and_mismatched_models_with_status_2(saved, tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / META_FILE).write_text("[]")
    run = ["simulate", "basic", "--controller", "dnc", "--agents", "8", "--time", "1"]
    out = ["--out", str(tmp_path / "sim"), "--quiet"]
    assert main([*run, "--model", str(bad), *out]) == 2
    assert "format" in _one_line_error(capsys)
    # Without --model the recommended model flies (tests/test_catalogue.py); a name that
    # is neither a shipped model nor a folder is refused, naming it.
    assert main([*run, "--model", "no-such-model", *out]) == 2
    assert "no-such-model" in _one_line_error(capsys)
    assert main(["simulate", "predator", *run[2:], "--model", str(saved["dnn"]), *out]) == 2
    assert "trained on scenario 'basic'" in _one_line_error(capsys)
    assert main(["export", str(bad), "--onnx", str(tmp_path / "x.onnx")]) == 2
    _one_line_error(capsys)
    assert not (tmp_path / "sim").exists() and not (tmp_path / "x.onnx").exists()


class FakeDataset:
    """What ``neuroflock.workflows.dataset.reader.open_dataset`` returns, for a CLI test."""

    def __init__(self, runs: int = 4, k: int = 12, n: int = 8):
        rng = np.random.default_rng(0)
        self.features = rng.normal(size=(runs, k, n, 24)).astype(np.float32)
        a = rng.normal(size=(24, 2)).astype(np.float32) / 5
        self.labels = np.tanh(self.features @ a).astype(np.float32)
        self.config = RunConfig(scenario=ScenarioConfig(agents=n), runs=runs, time=3.6)
        self.encoding = "relative"
        self.complete = True
        self.meta = {
            "config": {"scenario": {"name": "basic"}, "plant": {"amax": AMAX}},
            "seeds": {"seed": 0, "runs": list(range(runs))},
            "encoding": "relative",
            "neighbors": 5,
        }


def test_cli_train_and_export(tmp_path, monkeypatch, capsys):
    pytest.importorskip("onnx")
    import neuroflock.workflows.train.replay as replay

    monkeypatch.setattr(replay, "open_dataset", lambda path: FakeDataset())
    model = tmp_path / "model"
    args = ["--hidden", "8", "--layers", "1", "--epochs", "2", "--batch", "32", "--lr", "1e-3"]
    assert main(["train", "DATA", "--arch", "dnn", "--out", str(model), *args]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "2 epochs" in text
    doc = json.loads((model / META_FILE).read_text())
    assert doc["data"]["seeds"]["runs"] == [0, 1, 2, 3]
    assert doc["training"]["lr"] == 1e-3 and doc["architecture"]["parameters"] == 8 * 24 + 8 + 18
    # Same command again: resumes from the checkpoint (nothing left to do) ...
    assert main(["train", "DATA", "--out", str(model), *args, "--quiet"]) == 0
    # ... but another config is refused with a one-line error.
    assert main(["train", "DATA", "--out", str(model), *args[:-1], "1e-2", "--quiet"]) == 2
    assert "another training config" in _one_line_error(capsys)
    if require_or_none("onnxruntime"):
        assert main(["export", str(model), "--onnx", str(tmp_path / "m.onnx")]) == 0
        assert "matches the NumPy reference" in capsys.readouterr().out
    assert load_model(model).spec.hidden == 8  # and the closed loop runs it (test above)


def require_or_none(module: str):
    try:
        return require(module)
    except pytest.skip.Exception:
        return None


def test_numpy_inference_needs_neither_jax_nor_neuroflock(saved):
    """The NumPy path runs as a standalone file with JAX and neuroflock unimportable."""
    src = Path(__file__).parents[1] / "src" / "neuroflock" / "learning" / "numpy_infer.py"
    model = load_model(saved["dnn"])
    rng = np.random.default_rng(0)
    feats = (model.x_norm.mean + model.x_norm.std * rng.normal(size=(7, 24))).astype(np.float32)
    want, _ = NumpyPolicy.from_trained(model).step(feats, ())
    out = run_without_jax(
        f"""
        import importlib.util, numpy as np
        spec = importlib.util.spec_from_file_location("numpy_infer", {str(src)!r})
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        policy = mod.NumpyPolicy.load({str(saved["dnn"])!r})
        acc, _ = policy.step(np.array({feats.tolist()!r}, np.float32), ())
        print(repr(acc.tolist()))
        """
    )
    np.testing.assert_allclose(np.array(eval(out)), want, atol=1e-6)


def test_numpy_encoder_matches_jax_with_a_predator():
    scen = get_scenario("predator")
    cfg = RunConfig(scenario=ScenarioConfig(name="predator", agents=9), runs=1, seed=2)
    state = initial_state(cfg)
    from neuroflock.learning.features import encode

    want = np.asarray(encode(state, scen, "absolute"))[0]
    got = np_encode(
        np.asarray(state.pos[0]), np.asarray(state.vel[0]), encoding="absolute",
        pred_pos=np.asarray(state.pred_pos[0, 0]), pred_vel=np.asarray(state.pred_vel[0, 0]),
    )  # fmt: skip
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert got.shape == (9, 28)


def test_3d_dnc_commands_bounded_3d_accelerations():
    model = make_model("dnn", scenario="basic3d")
    assert (model.spec.hidden, model.spec.activation, model.spec.inputs) == (84, "relu", 36)
    cfg = RunConfig(scenario=ScenarioConfig(name="basic3d", agents=8), runs=2, seed=4)
    ctrl, params = make_dnc(model, get_scenario("basic3d"), AMAX)
    acc, carry = jax.jit(ctrl.step)(params, initial_state(cfg), ())
    assert acc.shape == (2, 8, 3) and carry == ()
    assert np.max(np.linalg.norm(np.asarray(acc), axis=-1)) <= AMAX * (1 + 1e-6)
