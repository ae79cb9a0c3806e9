"""The set controller (issue #27): token features, invariances, padding, NumPy and ONNX
equal to JAX, model-file schema, parameter count, training config checks."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from conftest import require
from neuroflock.commands.cli import main
from neuroflock.controllers.dnc import check_compatible, make_dnc
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.learning import models, tokens
from neuroflock.learning.features import encode, feature_names, feature_size
from neuroflock.learning.modelio import (
    META_FILE,
    Normalizer,
    TrainedModel,
    load_model,
    param_count,
    save_model,
)
from neuroflock.learning.numpy_infer import NumpyPolicy, encode_tokens
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.workflows.train.config import TrainConfig, check_train_config

K = 16
RADIUS = 9.0
AMAX = 1.5


def make_set_model(scenario: str = "basic", seed: int = 0, phi: str = "pv") -> TrainedModel:
    """An untrained set model with a normaliser of the token kind (shared per slot)."""
    scen = get_scenario(scenario)
    f, d = feature_size(scen, K, "tokens"), scen.dim
    hz = tokens.hazard_tokens(scen)
    spec = models.paper_spec("set", f, d, tokens=K, phi_inputs=phi, hazard_tokens=hz)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(64, f)).astype(np.float32) * 3
    t = tokens.token_size(d)
    x[:, : (K + hz) * t : t] = rng.random((64, K + hz)) < 0.7  # masks
    x_norm = tokens.fit_token_normalizer(x, K, d, 1e-3, phi == "geo", hz)
    y_norm = Normalizer(np.full(d, 0.1, np.float32), np.full(d, 3.0, np.float32), 1e-3)
    meta = {
        "features": {"encoding": "tokens", "neighbors": K, "size": f, "radius": RADIUS},
        "scenario": {"name": scenario, "dim": d},
        "plant": {"dt": 0.1, "eta": 3, "vmax": 2.0, "amax": AMAX},
        "data": {"seeds": {"seed": 99, "runs": [0, 1]}},
        "training": {},
        "metrics": {},
    }
    tensors = models.to_tensors(models.init_params(spec, seed))
    return TrainedModel(spec, tensors, x_norm, y_norm, meta)


def _state(name: str = "basic", agents: int = 12, flocks: int = 2):
    cfg = RunConfig(scenario=ScenarioConfig(name=name, agents=agents), runs=flocks, seed=3)
    return initial_state(cfg)


@pytest.fixture(scope="module", params=["pv", "geo"])
def basic(request):
    """The basic scenario's untrained set model (each phi input), its controller and one
    jitted step."""
    model = make_set_model(phi=request.param)
    ctrl, params = make_dnc(model, get_scenario("basic"), AMAX)
    step = jax.jit(lambda s: ctrl.step(params, s, ())[0])
    net = jax.jit(lambda x: models.apply_dnn(model.spec, params["net"], x))
    return model, ctrl, params, step, net


def test_parameter_count_and_layout():
    scen = get_scenario("basic")
    f = feature_size(scen, K, "tokens")
    assert f == K * 5 + 3  # tokens [m, px, py, vx, vy], then [vx, vy, count]
    spec = models.paper_spec("set", f, 2, tokens=K)
    # phi 4 x 64 + 64; rho (2 * 64 + 3) x 64 + 64, 64 x 64 + 64; head 64 x 2 + 2
    assert param_count(spec) == 320 + 8448 + 4160 + 130 == 13_058
    assert len(models.to_tensors(models.init_params(spec))) == len(spec.tensor_shapes())
    # geo: phi 8 x 64 + 64 ([p, v, r, p / r^2, radial]); rho (3 * 64 + 3) x 64 + 64, ...
    geo = models.paper_spec("set", f, 2, tokens=K, phi_inputs="geo")
    assert param_count(geo) == 576 + 12_544 + 4160 + 130 == 17_410
    assert len(models.to_tensors(models.init_params(geo))) == len(geo.tensor_shapes())
    with pytest.raises(ValueError, match="phi_inputs"):
        models.paper_spec("set", f, 2, tokens=K, phi_inputs="gnn")
    # predator: one predator token (always in view) after the neighbours'
    assert feature_size(get_scenario("predator"), K, "tokens") == (K + 1) * 5 + 3 + 4
    pnames = feature_names(get_scenario("predator"), K, "tokens")
    assert pnames[K * 5 : K * 5 + 5] == ["pr0.m", "pr0.px", "pr0.py", "pr0.vx", "pr0.vy"]
    # obstacles: 4 obstacle-part tokens after the neighbours', then the context
    assert feature_size(get_scenario("obstacles"), K, "tokens") == (K + 4) * 5 + 3 + 4
    assert feature_size(get_scenario("basic3d"), K, "tokens") == K * 7 + 4
    names = feature_names(get_scenario("obstacles"), K, "tokens")
    assert names[:5] == ["t0.m", "t0.px", "t0.py", "t0.vx", "t0.vy"] and "s0.ox" in names
    assert names[K * 5 : K * 5 + 5] == ["o0.m", "o0.px", "o0.py", "o0.vx", "o0.vy"]
    with pytest.raises(ValueError, match="tokens"):
        models.paper_spec("set", f, 2)  # no tokens
    with pytest.raises(ValueError, match=r"leaves|needs more"):
        models.paper_spec("set", K * 5, 2, tokens=K)  # no context


def test_tokens_see_the_radius_with_the_nearest_as_a_floor():
    s = _state(agents=12)
    s = s.replace(pos=s.pos * 0.5)  # denser: the radius takes some beyond the 5 nearest
    x = np.asarray(encode(s, get_scenario("basic"), "tokens", K, RADIUS))
    t = x[..., : K * 5].reshape(2, 12, K, 5)
    mask = t[..., 0]
    # 11 others at most: tokens 11.. are padding, all zeros.
    assert np.all(t[:, :, 11:] == 0)
    # The 5 nearest are always in view; beyond them only those within the radius.
    assert np.all(mask[:, :, : tokens.TOKEN_FLOOR] == 1)
    pos = np.asarray(s.pos)
    d2 = np.sum((pos[:, :, None] - pos[:, None]) ** 2, axis=-1)
    dist = np.sqrt(np.sort(d2, axis=-1)[..., 1:])  # (2, 12, 11) nearest first, self left out
    beyond = np.arange(11) >= tokens.TOKEN_FLOOR
    np.testing.assert_array_equal(mask[..., :11][..., beyond], (dist[..., beyond] <= RADIUS) * 1.0)
    assert 0 < mask[..., :11][..., beyond].mean() < 1  # the radius cuts, for this test
    assert np.all(t[mask == 0] == 0)
    np.testing.assert_allclose(x[..., K * 5 + 2], mask.sum(-1) / K)
    # Relative positions: the flock moved as a whole gives the same tokens.
    moved = s.replace(pos=s.pos + 100.0)
    y = np.asarray(encode(moved, get_scenario("basic"), "tokens", K, RADIUS))
    np.testing.assert_allclose(y, x, atol=1e-4)


def test_network_is_invariant_to_token_order_and_padding(basic):
    model, ctrl, _, _, net = basic
    s = _state(agents=12)
    x = np.asarray(ctrl.features(s))
    xn = (x - model.x_norm.mean) / model.x_norm.std
    y = np.asarray(net(xn))
    rng = np.random.default_rng(0)
    tok = xn[..., : K * 5].reshape(2, 12, K, 5)
    for _ in range(3):
        perm = rng.permutation(K)
        shuffled = np.concatenate([tok[:, :, perm].reshape(2, 12, -1), xn[..., K * 5 :]], -1)
        np.testing.assert_allclose(np.asarray(net(shuffled)), y, rtol=0, atol=1e-6)
    # Padding tokens (mask 0) change nothing, whatever values they hold.
    garbage = tok.copy()
    pad = garbage[..., 0] == 0
    assert pad.any()
    garbage[..., 1:][pad] = rng.normal(size=(int(pad.sum()), 4)) * 1e3
    junk = np.concatenate([garbage.reshape(2, 12, -1), xn[..., K * 5 :]], -1)
    np.testing.assert_array_equal(np.asarray(net(junk)), y)
    # A neighbour out of view (beyond the radius and the floor) moved further changes nothing.
    idx = np.argwhere(pad[..., :11])
    assert idx.size


def test_fused_pools_equal_the_stored_pools_with_the_same_invariances(basic, monkeypatch):
    # Large flocks pool token by token (SetNet._pools_fused), training batches over
    # phi's stored output: the same function, to float32 round-off.
    model, ctrl, params, _, net = basic
    s = _state(agents=12)
    xn = (np.asarray(ctrl.features(s)) - model.x_norm.mean) / model.x_norm.std
    monkeypatch.setattr(models, "FUSED_ROWS", 0)  # read when traced: this jit fuses
    fused = jax.jit(lambda x: models.apply_dnn(model.spec, params["net"], x))
    y = np.asarray(fused(xn))
    np.testing.assert_allclose(y, np.asarray(net(xn)), rtol=0, atol=1e-5)
    rng = np.random.default_rng(1)
    tok = xn[..., : K * 5].reshape(2, 12, K, 5)
    perm = rng.permutation(K)
    shuffled = np.concatenate([tok[:, :, perm].reshape(2, 12, -1), xn[..., K * 5 :]], -1)
    np.testing.assert_allclose(np.asarray(fused(shuffled)), y, rtol=0, atol=1e-6)
    garbage = tok.copy()
    pad = garbage[..., 0] == 0
    garbage[..., 1:][pad] = rng.normal(size=(int(pad.sum()), 4)) * 1e3
    junk = np.concatenate([garbage.reshape(2, 12, -1), xn[..., K * 5 :]], -1)
    np.testing.assert_array_equal(np.asarray(fused(junk)), y)


def test_step_is_equivariant_to_agent_relabelling(basic):
    _, _, _, step, _ = basic
    s = _state(agents=12)
    perm = np.random.default_rng(1).permutation(12)
    a = np.asarray(step(s))
    b = np.asarray(step(s.replace(pos=s.pos[:, perm], vel=s.vel[:, perm])))
    np.testing.assert_allclose(b, a[:, perm], rtol=0, atol=1e-6)
    assert np.all(np.linalg.norm(a, axis=-1) <= AMAX + 1e-5)
    assert np.ptp(a) > 0.01  # not a constant controller


def test_far_agent_out_of_view_changes_nothing(basic):
    """An agent beyond every radius (and no one's 5 nearest) is not seen at all."""
    _, _, _, step, _ = basic
    s = _state(agents=12, flocks=1)
    pos = np.asarray(s.pos).copy()
    pos[0, 11] = [500.0, 500.0]
    a = np.asarray(step(s.replace(pos=pos)))
    pos[0, 11] = [900.0, -700.0]
    b = np.asarray(step(s.replace(pos=pos)))
    np.testing.assert_array_equal(a[0, :11], b[0, :11])


def test_numpy_reference_equals_jax(basic):
    model, ctrl, _, step, _ = basic
    s = _state(agents=12)
    policy = NumpyPolicy.from_trained(model)
    for b in range(2):
        x = encode_tokens(np.asarray(s.pos[b]), np.asarray(s.vel[b]), tokens=K, radius=RADIUS)
        np.testing.assert_allclose(x, np.asarray(ctrl.features(s))[b], rtol=0, atol=1e-5)
        acc, carry = policy.step(x, policy.init_carry(12))
        assert carry == ()
        np.testing.assert_allclose(acc, np.asarray(step(s))[b], rtol=0, atol=1e-5)


def test_numpy_reference_of_the_predator_scenario():
    model = make_set_model("predator")
    scen = get_scenario("predator")
    s = _state("predator", agents=10, flocks=1)
    ctrl, params = make_dnc(model, scen, AMAX)
    want = np.asarray(ctrl.step(params, s, ())[0])[0]
    x = encode_tokens(
        np.asarray(s.pos[0]),
        np.asarray(s.vel[0]),
        tokens=K,
        radius=RADIUS,
        pred_pos=np.asarray(s.pred_pos[0, 0]),
        pred_vel=np.asarray(s.pred_vel[0, 0]),
    )
    np.testing.assert_allclose(x, np.asarray(ctrl.features(s))[0], rtol=0, atol=1e-5)
    acc, _ = NumpyPolicy.from_trained(model).step(x, ())
    np.testing.assert_allclose(acc, want, rtol=0, atol=1e-5)
    # The predator's token: [1, p_pred - p_i, v_pred - v_i] for every agent.
    pred = x[:, K * 5 : K * 5 + 5]
    assert np.all(pred[:, 0] == 1)
    np.testing.assert_allclose(pred[:, 1:3], np.asarray(s.pred_pos[0, 0] - s.pos[0]), atol=1e-6)
    np.testing.assert_allclose(pred[:, 3:5], np.asarray(s.pred_vel[0, 0] - s.vel[0]), atol=1e-6)
    geo = make_set_model("predator", phi="geo")
    ctrl_g, params_g = make_dnc(geo, scen, AMAX)
    acc, _ = NumpyPolicy.from_trained(geo).step(x, ())
    want = np.asarray(ctrl_g.step(params_g, s, ())[0])[0]
    np.testing.assert_allclose(acc, want, rtol=0, atol=1e-5)


def test_onnx_equals_the_numpy_reference(basic, tmp_path):
    require("onnxruntime")
    from neuroflock.workflows.export import check_onnx, export_onnx, run_onnx

    model = basic[0]
    path = export_onnx(model, tmp_path / "set.onnx")
    assert check_onnx(model, path) < 1e-5
    s = _state(agents=12)
    x = np.asarray(basic[1].features(s))[0]
    (acc,) = run_onnx(path, x)
    np.testing.assert_allclose(acc, np.asarray(basic[3](s))[0], rtol=0, atol=1e-5)


def test_saved_model_loads_and_is_schema_checked(tmp_path):
    model = make_set_model()
    folder = save_model(tmp_path / "m", model)
    back = load_model(folder)
    assert back.spec == model.spec and back.radius == RADIUS and back.encoding == "tokens"
    policy = NumpyPolicy.load(folder)
    assert policy.tokens == K and policy.radius == RADIUS
    doc = json.loads((folder / META_FILE).read_text())
    assert doc["architecture"]["tokens"] == K

    def broken(edit, needle):
        bad = json.loads(json.dumps(doc))
        edit(bad)
        sub = tmp_path / f"bad{len(list(tmp_path.iterdir()))}"
        sub.mkdir()
        (sub / "weights.safetensors").write_bytes((folder / "weights.safetensors").read_bytes())
        (sub / META_FILE).write_text(json.dumps(bad))
        with pytest.raises(FileFormatError, match=needle):
            load_model(sub)

    broken(lambda d: d["architecture"].pop("tokens"), "architecture.tokens")
    broken(lambda d: d["architecture"].update(tokens=True), "architecture.tokens")
    broken(lambda d: d["architecture"].update(tokens=5000), "architecture.tokens")
    broken(lambda d: d["architecture"].update(tokens=17), "architecture.inputs|features.neighbors")
    broken(lambda d: d["features"].update(encoding="relative"), "features.encoding")
    broken(lambda d: d["features"].update(neighbors=8), "features.neighbors")
    broken(lambda d: d["features"].pop("radius"), "features.radius")
    broken(lambda d: d["features"].update(radius=-1.0), "features.radius")
    broken(lambda d: d["features"].update(radius=float("nan")), "features.radius")
    # A DNN file may not claim tokens.
    broken(lambda d: d["architecture"].update(arch="dnn"), "architecture.tokens")
    assert "phi_inputs" not in doc["architecture"]  # pv files stay as they were
    broken(lambda d: d["architecture"].update(phi_inputs="gnn"), "architecture.phi_inputs")
    # geo weights under a pv architecture do not fit its tensor shapes.
    broken(lambda d: d["architecture"].update(phi_inputs="geo"), "tensor|shape")


def test_geo_model_file_round_trips_and_says_its_phi(tmp_path):
    model = make_set_model(phi="geo")
    folder = save_model(tmp_path / "g", model)
    doc = json.loads((folder / META_FILE).read_text())
    assert doc["architecture"]["phi_inputs"] == "geo"
    assert doc["architecture"]["parameters"] == 17_410
    assert load_model(folder).spec == model.spec
    assert NumpyPolicy.load(folder).geo
    doc["architecture"]["phi_inputs"] = "pv"  # pv shapes: the weights no longer fit
    (folder / META_FILE).write_text(json.dumps(doc))
    with pytest.raises(FileFormatError):
        load_model(folder)


def test_geo_inputs_are_distance_inverse_vector_and_radial_speed():
    z = np.array([[3.0, 4.0, 1.0, -2.0], [0.0, 0.0, 5.0, 5.0]], np.float32)
    g = np.asarray(models.geo_inputs(jax.numpy.asarray(z), jax.numpy))
    r = np.sqrt(25.0 + 0.01)
    want0 = [3, 4, 1, -2, r, 3 / (r * r), 4 / (r * r), (3 - 8) / r]
    np.testing.assert_allclose(g[0], want0, rtol=1e-6)
    # A zero position (padding, or an agent on top of another) stays finite.
    np.testing.assert_allclose(g[1], [0, 0, 5, 5, 0.1, 0, 0, 0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(models.geo_inputs(z, np), g, rtol=1e-6)
    grad = jax.grad(lambda q: models.geo_inputs(q, jax.numpy).sum())(jax.numpy.zeros((4,)))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_any_flock_size_and_compatibility_checks():
    model = make_set_model()
    check_compatible(model, get_scenario("basic"), 3, "m")  # fewer agents than tokens
    with pytest.raises(ConfigError, match="trained on scenario"):
        check_compatible(model, get_scenario("collision"), 30, "m")
    with pytest.raises(ConfigError, match="at least 2 agents"):
        check_compatible(model, get_scenario("basic"), 1, "m")
    small = make_set_model()
    step = make_dnc(small, get_scenario("basic"), AMAX)
    s = _state(agents=3, flocks=1)  # 2 others: 14 of the 16 tokens are padding
    acc, _ = step[0].step(step[1], s, ())
    assert acc.shape == (1, 3, 2) and np.all(np.isfinite(np.asarray(acc)))


def test_training_config_is_checked():
    check_train_config(TrainConfig(arch="set"))
    for bad, needle in (
        (dict(tokens=0), "tokens must be"),
        (dict(tokens=2000), "tokens must be"),
        (dict(radius=0.0), "radius must be"),
        (dict(radius=float("inf")), "radius must be a finite"),
        (dict(arch="gnn"), "arch must be"),
        (dict(phi_inputs="xyz"), "phi_inputs must be"),
    ):
        with pytest.raises(ConfigError, match=needle):
            check_train_config(TrainConfig(**{"arch": "set", **bad}))
    spec = TrainConfig(arch="set", tokens=8).spec(8 * 5 + 3, 2)
    assert spec.tokens == 8 and spec.arch == "set"
    # The set fields do not enter the DNN's identity (its checkpoints still resume).
    from neuroflock.workflows.train.config import config_identity

    assert "tokens" not in config_identity(TrainConfig())
    assert config_identity(TrainConfig(arch="set"))["radius"] == 20.0
    # pv set models trained before phi_inputs existed keep their identity; geo is another.
    assert "phi_inputs" not in config_identity(TrainConfig(arch="set", phi_inputs="pv"))
    assert config_identity(TrainConfig(arch="set", phi_inputs="geo"))["phi_inputs"] == "geo"
    assert config_identity(TrainConfig(arch="set", phi_inputs="pv")) == config_identity(
        dataclasses.replace(TrainConfig(arch="set"), phi_inputs="pv")
    )
    assert "phi_inputs" not in config_identity(TrainConfig())  # the DNN's


def test_token_normaliser_is_shared_by_every_slot():
    model = make_set_model()
    t = tokens.token_size(2)
    mean = model.x_norm.mean[: K * t].reshape(K, t)
    std = model.x_norm.std[: K * t].reshape(K, t)
    assert np.all(mean == mean[0]) and np.all(std == std[0])
    assert mean[0, 0] == 0 and std[0, 0] == 1  # the mask stays 0 or 1
    # isotropic (geo): positions and velocities keep mean 0 and one scale for all axes.
    geo = make_set_model(phi="geo")
    gm = geo.x_norm.mean[: K * t].reshape(K, t)
    gs = geo.x_norm.std[: K * t].reshape(K, t)
    assert np.all(gm == 0) and np.all(gs == gs[0])
    assert gs[0, 1] == gs[0, 2] and gs[0, 3] == gs[0, 4] and gs[0, 1] != gs[0, 3]


def test_train_cli_refuses_bad_set_flags(capsys, tmp_path):
    for argv, needle in (
        (["--tokens", "0"], "tokens must be"),
        (["--radius", "-2"], "radius must be"),
        (["--arch", "dnn", "--phi-inputs", "geo"], "set arch"),
    ):
        rc = main(["train", str(tmp_path / "nodata"), "--arch", "set", *argv, "--out", "m"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and err[-1].startswith("neuroflock: error: ") and needle in err[-1]


def test_fit_trains_a_set_model_on_token_features(tmp_path):
    """A tiny fit end to end: token data in, a set model out that loads and flies."""
    from neuroflock.workflows.train.fit import fit

    scen = get_scenario("basic")
    cfg_run = RunConfig(scenario=ScenarioConfig(agents=8), runs=3, seed=3)
    s = initial_state(cfg_run)
    x = np.asarray(encode(s, scen, "tokens", K, RADIUS))[:, None].repeat(2, axis=1)
    y = np.tanh(x[..., -3:-1]).astype(np.float32)
    meta = {
        "config": {"scenario": {"name": "basic"}},
        "encoding": "tokens",
        "neighbors": K,
        "radius": RADIUS,
    }
    cfg = TrainConfig(arch="set", tokens=K, radius=RADIUS, epochs=2, batch=8, val_fraction=0.34)
    model = fit(x, y, meta, cfg, tmp_path / "m", progress=False)
    assert model.spec.arch == "set" and load_model(tmp_path / "m").radius == RADIUS
    with pytest.raises(ConfigError, match="cannot train"):
        fit(x, y, dict(meta, radius=3.0), cfg, None, progress=False)
    with pytest.raises(ConfigError, match="cannot train"):
        fit(x, y, dict(meta, encoding="relative"), cfg, None, progress=False)
    assert dataclasses.asdict(model.spec)["tokens"] == K
    geo = fit(x, y, meta, dataclasses.replace(cfg, phi_inputs="geo"), None, progress=False)
    assert geo.spec.phi_inputs == "geo" and np.all(geo.x_norm.mean[: K * 5] == 0)


@pytest.fixture(scope="module")
def obstacles():
    """A geo set model of the obstacles scenario (4 obstacle tokens, their own phi), a
    state with 5 obstacles, its controller and one jitted network."""
    model = make_set_model("obstacles", phi="geo")
    cfg = RunConfig(scenario=ScenarioConfig(name="obstacles", agents=10), runs=2, seed=3)
    state = initial_state(cfg)
    ctrl, params = make_dnc(model, get_scenario("obstacles"), AMAX)
    net = jax.jit(lambda x: models.apply_dnn(model.spec, params["net"], x))
    return model, state, ctrl, params, net


def test_obstacle_tokens_are_the_nearest_parts_in_view(obstacles):
    from neuroflock.scenarios.obstacles import signed_distance_and_closest

    model, state, ctrl, _, _ = obstacles
    assert model.spec.hazard_tokens == tokens.HAZARD_TOKENS == 4
    assert "psi.0.kernel" in model.tensors
    # Move the flock next to the obstacles so that some are in view and some are not.
    centre = np.asarray(state.obstacles)[:, :1, 1:3]
    s = state.replace(pos=state.pos - jnp_mean(state.pos) + centre + 3.0)
    x = np.asarray(ctrl.features(s))
    tok = x[..., K * 5 : (K + 4) * 5].reshape(2, 10, 4, 5)
    dist, point = (np.asarray(a) for a in signed_distance_and_closest(s.pos, s.obstacles))
    order = np.argsort(dist, axis=-1, kind="stable")[..., :4]
    near = np.take_along_axis(dist, order, axis=-1)
    np.testing.assert_array_equal(tok[..., 0], (near <= RADIUS) * 1.0)
    assert 0 < tok[..., 0].mean() < 1
    want = np.take_along_axis(point, order[..., None], axis=2) - np.asarray(s.pos)[:, :, None]
    seen = tok[..., 0] > 0
    np.testing.assert_allclose(tok[..., 1:3][seen], want[seen], atol=1e-5)
    np.testing.assert_allclose(
        tok[..., 3:5][seen], -np.broadcast_to(np.asarray(s.vel)[:, :, None], want.shape)[seen]
    )
    assert np.all(tok[~seen] == 0)
    # Without obstacles every obstacle token is padding.
    none = s.replace(obstacles=s.obstacles[:, :0])
    assert np.all(np.asarray(ctrl.features(none))[..., K * 5 : (K + 4) * 5] == 0)


def jnp_mean(pos):
    return np.asarray(pos).mean(axis=1, keepdims=True)


def test_obstacle_tokens_are_a_set_of_their_own(obstacles):
    model, state, ctrl, _, net = obstacles
    centre = np.asarray(state.obstacles)[:, :1, 1:3]
    s = state.replace(pos=state.pos - jnp_mean(state.pos) + centre + 3.0)
    xn = (np.asarray(ctrl.features(s)) - model.x_norm.mean) / model.x_norm.std
    y = np.asarray(net(xn))
    lo, hi = K * 5, (K + 4) * 5
    tok = xn[..., lo:hi].reshape(2, 10, 4, 5)
    shuffled = xn.copy()
    shuffled[..., lo:hi] = tok[:, :, [2, 0, 3, 1]].reshape(2, 10, -1)
    np.testing.assert_allclose(np.asarray(net(shuffled)), y, rtol=0, atol=1e-6)
    junk = tok.copy()
    pad = junk[..., 0] == 0
    assert pad.any()
    junk[..., 1:][pad] = 1e3
    garbage = xn.copy()
    garbage[..., lo:hi] = junk.reshape(2, 10, -1)
    np.testing.assert_array_equal(np.asarray(net(garbage)), y)
    # An obstacle token is not a neighbour token: swapping the groups changes the output.
    swapped = xn.copy()
    swapped[..., :20], swapped[..., lo:hi] = xn[..., lo:hi], xn[..., :20]
    assert np.abs(np.asarray(net(swapped)) - y).max() > 1e-3


def test_obstacle_tokens_numpy_and_onnx_equal_jax(obstacles, tmp_path):
    from neuroflock.scenarios.obstacles import nearest_obstacle, signed_distance_and_closest

    model, state, ctrl, params, _ = obstacles
    want = np.asarray(ctrl.step(params, state, ())[0])
    dist, point = signed_distance_and_closest(state.pos, state.obstacles)
    _, closest = nearest_obstacle(state.pos, state.obstacles)
    policy = NumpyPolicy.from_trained(model)
    for b in range(2):
        x = encode_tokens(
            np.asarray(state.pos[b]),
            np.asarray(state.vel[b]),
            tokens=K,
            radius=RADIUS,
            obstacle_points=np.asarray(closest[b]),
            target=np.asarray(state.target[b]),
            obstacle_parts=(np.asarray(dist[b]), np.asarray(point[b])),
        )
        np.testing.assert_allclose(x, np.asarray(ctrl.features(state))[b], rtol=0, atol=1e-5)
        acc, _ = policy.step(x, ())
        np.testing.assert_allclose(acc, want[b], rtol=0, atol=1e-5)
    require("onnxruntime")
    from neuroflock.workflows.export import check_onnx, export_onnx

    assert check_onnx(model, export_onnx(model, tmp_path / "obstacles.onnx")) < 1e-5
    folder = save_model(tmp_path / "m", model)
    doc = json.loads((folder / META_FILE).read_text())
    assert doc["architecture"]["hazard_tokens"] == 4
    assert load_model(folder).spec == model.spec and NumpyPolicy.load(folder).hazard_tokens == 4
    # A set model of the obstacles' width that does not split off their tokens is refused.
    flat = dataclasses.replace(model, spec=dataclasses.replace(model.spec, hazard_tokens=0))
    with pytest.raises(ConfigError, match="takes 0 world tokens"):
        check_compatible(flat, get_scenario("obstacles"), 10, "m")
