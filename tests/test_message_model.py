"""A message-passing model as a model folder (issue #41): the ``message`` arch of
``model.json`` (schema, parameter count, weights shapes), an exact round trip, and the
folder flown by ``--controller dnc --model FOLDER`` (simulate, evaluate, the safety
filter, delay; local-view perturbations and ensembles refused)."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from model_files import edited_copy, hidden9
from neuroflock import simulate
from neuroflock.commands.cli import main
from neuroflock.controllers import make_controller
from neuroflock.controllers.message import MessageDNC, make_message, message_params, to_model
from neuroflock.controllers.perturb import LossyLinks, Perturbed
from neuroflock.core.config import PlantConfig, RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.fields import override
from neuroflock.core.state import bound_norm
from neuroflock.learning import message
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import META_FILE, load_model, param_count, save_model
from neuroflock.learning.models import to_tensors
from neuroflock.scenarios import get_scenario, initial_state

K = 6
RADIUS = 4.0
AMAX = 1.5


def _spec(scenario: str = "basic", **kw) -> message.MessageSpec:
    scen = get_scenario(scenario)
    f = feature_size(scen, K, "tokens")
    base = dict(hidden=8, layers=1, rounds=2, width=4, carry=True)
    return message.MessageSpec(f, scen.dim, K, **(base | kw))


def _params(spec: message.MessageSpec) -> dict:
    rng = np.random.default_rng(0)
    f = spec.inputs
    x_norm = (rng.normal(size=f) * 0.1, 1.0 + rng.random(f))
    y_norm = (rng.normal(size=spec.outputs) * 0.1, 1.0 + rng.random(spec.outputs))
    return message_params(message.init_params(spec, 3), x_norm, y_norm)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A random-init message model (carry on) saved as a folder; its in-memory twin."""
    spec = _spec()
    ctrl = make_message(spec, get_scenario("basic"), RADIUS, AMAX)
    params = _params(spec)
    folder = tmp_path_factory.mktemp("msg") / "model"
    save_model(folder, to_model(ctrl, params, PlantConfig(amax=AMAX), {"provenance": {"t": 1}}))
    return folder, ctrl, params


@pytest.mark.parametrize(
    "scenario,kw",
    [("basic", {}), ("predator", {"carry": False, "phi_inputs": "pv", "layers": 3})],
)
def test_tensor_shapes_are_the_modules(scenario, kw):
    """The file's tensor names and shapes are the flax module's, its count the closed form."""
    spec = _spec(scenario, **kw)
    got = {k: v.shape for k, v in to_tensors(message.init_params(spec)).items()}
    assert got == spec.tensor_shapes()
    assert param_count(spec) == message.param_count(spec)
    assert spec.arch == "message"


def test_round_trip_is_exact(tiny):
    folder, ctrl, params = tiny
    model = load_model(folder)
    assert model.spec == ctrl.spec and model.radius == RADIUS and model.scenario == "basic"
    assert model.meta["provenance"] == {"t": 1}
    back = message.from_tensors(model.spec, model.tensors)
    for a, b in zip(jax.tree.leaves(params["net"]), jax.tree.leaves(back), strict=True):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    for key in ("x_mean", "x_std", "y_mean", "y_std"):
        norm = model.x_norm if key[0] == "x" else model.y_norm
        assert np.array_equal(getattr(norm, key[2:]), np.asarray(params[key]))
    doc = json.loads((folder / META_FILE).read_text())
    assert doc["architecture"]["parameters"] == message.param_count(ctrl.spec)


def test_the_dnc_factory_builds_the_same_controller(tiny):
    """``controller = dnc, model = FOLDER`` gives MessageDNC, bit-equal steps (carry too)."""
    folder, ctrl, params = tiny
    cfg = RunConfig(
        controller="dnc", model=str(folder), scenario=ScenarioConfig(agents=8), runs=2, seed=4
    )
    cfg = override(cfg, {"plant.amax": AMAX})
    got, got_params = make_controller(cfg, get_scenario("basic"))
    assert isinstance(got, MessageDNC) and got == ctrl
    state = initial_state(cfg)
    ca, cb = got.init(got_params, state), ctrl.init(params, state)
    step_a, step_b = jax.jit(got.step), jax.jit(ctrl.step)
    for _ in range(3):
        (a, ca), (b, cb) = step_a(got_params, state, ca), step_b(params, state, cb)
        assert np.array_equal(np.asarray(a), np.asarray(b))
        assert np.array_equal(np.asarray(ca), np.asarray(cb))


@pytest.mark.parametrize(
    "change,expect",
    [
        (lambda d: d["architecture"].pop("width"), "architecture.width is missing"),
        (lambda d: d["architecture"].pop("parameters"), "architecture.parameters is missing"),
        (lambda d: d["architecture"].update(carry=1), "architecture.carry expects"),
        (lambda d: d["architecture"].update(rounds=-1), "architecture.rounds must be"),
        (lambda d: d["architecture"].update(activation="tanh"), "architecture.activation"),
        (lambda d: d["architecture"].update(nope=1), "unknown config key 'architecture.nope'"),
        (
            lambda d: d["architecture"].update(parameters=d["architecture"]["parameters"] + 1),
            "architecture.parameters is 795, the spec implies 794",
        ),
        (lambda d: d["features"].update(radius=0.0), "features.radius must be > 0"),
        (lambda d: d["features"].update(neighbors=5), "features.neighbors is 5"),
        (lambda d: d["normalizer"]["inputs"]["mean"].pop(), "normalizer.inputs.mean must be"),
        (hidden9, "does not fit its architecture: tensor"),
    ],
)
def test_a_bad_file_is_one_line(tiny, tmp_path, change, expect):
    folder, _, _ = tiny
    bad = edited_copy(folder, tmp_path / "edited", change)
    with pytest.raises(FileFormatError) as err:
        load_model(bad)
    assert expect in str(err.value) and "\n" not in str(err.value)


def test_cli_simulate_and_evaluate_fly_the_folder(tiny, tmp_path):
    """``neuroflock simulate basic --controller dnc --model DIR``: 0, metrics, bounded,
    the first command the in-memory controller's; ``evaluate --controllers dnc:DIR``."""
    from neuroflock.core.io import load_trajectory

    folder, ctrl, params = tiny
    run = ["basic", "--agents", "8", "--time", "1", "--amax", str(AMAX), "--quiet"]
    out = tmp_path / "sim"
    sim = ["simulate", *run, "--controller", "dnc", "--model", str(folder), "--out", str(out)]
    assert main(sim) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["controller"] == "dnc" and math.isfinite(metrics["final_diameter_mean"])
    traj, _ = load_trajectory(out / "trajectories.npz")
    assert np.max(np.linalg.norm(traj.acc, axis=-1)) <= AMAX * (1 + 1e-6)
    cfg = RunConfig(scenario=ScenarioConfig(agents=8), runs=traj.acc.shape[0])
    state = initial_state(cfg)
    acc0, _ = ctrl.step(params, state, ctrl.init(params, state))
    np.testing.assert_allclose(traj.acc[:, 0], np.asarray(acc0), atol=1e-6)
    ev = tmp_path / "ev"
    cmd = ["evaluate", *run, "--controllers", f"dnc:{folder}", "--runs", "1"]
    assert main([*cmd, "--no-animation", "--out", str(ev)]) == 0
    assert (ev / "table.md").is_file()


def test_safety_filter_and_delay_fly_it(tiny):
    folder, _, _ = tiny
    cfg = RunConfig(controller="dnc", model=str(folder), scenario=ScenarioConfig(agents=8), runs=1)
    cfg = override(
        cfg,
        {"time": 1.0, "safety.filter": "cbf", "perturb.delay": 2, "perturb.wind": 0.1},
    )
    m = simulate(cfg).metrics
    assert math.isfinite(m.final_diameter_mean)


@pytest.mark.parametrize(
    "over,expect",
    [
        ({"perturb.pos_noise": 0.1}, "exchanges messages: sensing noise and predict"),
        (
            {"perturb.dropout": 0.3, "perturb.vel_noise": 0.1},
            "exchanges messages: sensing noise and predict",
        ),
        (
            {"perturb.delay": 2, "perturb.predict": "constant_velocity"},
            "exchanges messages: sensing noise and predict",
        ),
    ],
)
def test_local_views_are_refused(tiny, over, expect):
    folder, _, _ = tiny
    cfg = override(RunConfig(controller="dnc", model=str(folder)), over)
    with pytest.raises(ConfigError, match=expect):
        make_controller(cfg, get_scenario("basic"))


def test_an_ensemble_of_message_models_is_refused(tiny):
    folder, _, _ = tiny
    cfg = RunConfig(controller="dnc", model=f"{folder}+{folder}")
    with pytest.raises(ConfigError, match="is a message-passing model: it flies alone"):
        make_controller(cfg, get_scenario("basic"))


def test_the_one_flock_exports_point_to_the_per_agent_ones(tiny, tmp_path):
    """The single-graph ONNX export and the DNC's NumPy policy name the per-agent
    exports a message model has instead (tests/test_message_deploy.py)."""
    from neuroflock.learning.numpy_infer import NumpyPolicy
    from neuroflock.workflows.export import export_onnx

    folder, _, _ = tiny
    with pytest.raises(ConfigError, match=r"message-passing model .* per-agent graphs"):
        export_onnx(load_model(folder), tmp_path / "m.onnx")
    with pytest.raises(FileFormatError, match=r"load it with numpy_message\.MessagePolicy"):
        NumpyPolicy.load(folder)


def _study():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "studies" / "message_train.py"
    spec = importlib.util.spec_from_file_location("message_train", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_study_exports_a_checkpoint(tmp_path, monkeypatch):
    """``message_train.py --export-only``: the checkpoint's spec, weights and normalisers,
    the radius of ``--radius``, the training runs (whole runs of its states) refused by
    evaluate."""
    import dataclasses
    from pathlib import Path

    from neuroflock.core.config import load_config
    from neuroflock.workflows.evaluate import ControllerSpec, check_seeds

    study = _study()
    config = Path(__file__).resolve().parents[1] / "src/neuroflock/configs/paper/table1_basic.toml"
    cfg = load_config(config)
    spec = _spec(carry=False)
    params = _params(spec)
    norms = {k: v for k, v in params.items() if k != "net"}
    labels = np.zeros((3 * cfg.control_steps, 4, 2), np.float32)  # three runs' states
    meta = {"spec": dataclasses.asdict(spec)}
    study.save(tmp_path, 1, params["net"], (), norms, ({}, labels), meta)
    argv = ["message_train.py", "--out", str(tmp_path), "--config", str(config)]
    monkeypatch.setattr("sys.argv", [*argv, "--export-only", "--radius", "4"])
    assert study.main() == 0
    model = load_model(tmp_path / "model")
    assert model.spec == spec and model.radius == 4.0 and model.amax == cfg.plant.amax
    assert model.meta["data"]["seeds"]["runs"] == [0, 1, 2]
    assert model.meta["data"]["dagger_rounds"] == 1
    back = message.from_tensors(spec, model.tensors)
    for a, b in zip(jax.tree.leaves(params["net"]), jax.tree.leaves(back), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert np.array_equal(model.x_norm.std, np.asarray(params["x_std"]))
    run = RunConfig(controller="dnc", model=str(tmp_path / "model"), seed=1, runs=5)
    with pytest.raises(ConfigError, match=r"seed 1 runs 0\.\.2 were used to train"):
        check_seeds(run, [ControllerSpec("dnc", str(tmp_path / "model"))])


def test_its_models_row_names_the_rounds(tiny):
    from neuroflock.commands.models import model_summary
    from neuroflock.learning.modelio import read_meta

    row = model_summary("m", read_meta(tiny[0]))
    assert row["arch"] == "MESSAGE K 6, M 2 x W 4, carry, rho 1 x 8 relu, phi geo"
    assert row["parameters"] == message.param_count(tiny[1].spec)


def _lossy(tiny, over: dict):
    folder, _, _ = tiny
    cfg = override(RunConfig(controller="dnc", model=str(folder), runs=2), over)
    return make_controller(cfg, get_scenario("basic"))


def _first_step(ctrl, params, state):
    return jax.jit(ctrl.step)(params, state, jax.jit(ctrl.init)(params, state))[0]


def test_lost_messages_are_links_not_views(tiny):
    """dropout on a message model loses message links (seeded, per link and round):
    all links kept is the clean step; all lost is the step with every link
    cut; 30% differs from both and is the same on a rerun; with a delay the whole
    flock is seen late around it."""
    _, clean, params = tiny
    state = initial_state(RunConfig(scenario=ScenarioConfig(agents=8)), runs=2)
    feats, idx = clean.graph(state)
    shape = (clean.spec.rounds, *idx.shape)
    ref = {
        v: np.asarray(
            bound_norm(
                clean.network(params, feats, idx, clean.init(params, state), jnp.full(shape, v))[0],
                AMAX,
            )
        )
        for v in (True, False)
    }
    # (Different graphs: equal to round-off, not to the bit.)
    np.testing.assert_allclose(ref[True], _first_step(clean, params, state), atol=1e-6)
    for rate in (1e-9, 1.0):
        ctrl, p = _lossy(tiny, {"perturb.dropout": rate})
        assert isinstance(ctrl, LossyLinks)
        np.testing.assert_allclose(_first_step(ctrl, p, state), ref[rate < 0.5], atol=1e-6)
    ctrl, p = _lossy(tiny, {"perturb.dropout": 0.3})
    a, b = _first_step(ctrl, p, state), _first_step(ctrl, p, state)
    assert np.array_equal(a, b)
    assert np.abs(a - ref[True]).max() > 1e-3 and np.abs(a - ref[False]).max() > 1e-3
    ctrl, _ = _lossy(tiny, {"perturb.dropout": 0.3, "perturb.delay": 2})
    assert isinstance(ctrl, Perturbed) and isinstance(ctrl.inner, LossyLinks)
    assert not ctrl.p.sensing
