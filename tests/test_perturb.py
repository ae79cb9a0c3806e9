"""Perturbations between the world and the controller (issue #29): sensing noise,
delay, lost neighbours, actuation noise and wind, and the robustness sweep."""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.api import simulate
from neuroflock.commands.cli import main
from neuroflock.controllers import make_controller
from neuroflock.controllers.perturb import (
    FAR,
    Disturbed,
    Perturbation,
    Perturbed,
    base_key,
    sensing_levels,
)
from neuroflock.core.config import PerturbConfig, RunConfig, ScenarioConfig, run_identity
from neuroflock.core.errors import ConfigError
from neuroflock.plants import make_plant
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.simulation import LoopOptions, make_dynamics, run_closed_loop
from neuroflock.workflows import robustness
from neuroflock.workflows.robustness import parse_sweep, perturb_sweep

CFG = RunConfig(scenario=ScenarioConfig(name="basic", agents=8), runs=3, time=3.0, seed=5)
"""10 control steps of 3 flocks of 8 agents (Reynolds)."""
STEPS = CFG.control_steps


def _cfg(**perturb) -> RunConfig:
    return dataclasses.replace(CFG, perturb=PerturbConfig(**perturb))


@dataclass(frozen=True)
class Probe:
    """Flies no command and keeps, as its carry, the positions it was last shown."""

    name: str = "probe"

    def init(self, params, state):
        return jnp.zeros_like(state.pos)

    def step(self, params, state, carry):
        return jnp.zeros_like(state.pos), state.pos


def _run(controller, params, cfg=CFG, steps=STEPS):
    scen = get_scenario(cfg.scenario.name)
    plant = make_plant(cfg.plant, scen.dim)
    dyn = make_dynamics(plant, scen, cfg.scenario.predator_factor)
    return run_closed_loop(
        controller,
        params,
        initial_state(cfg),
        dyn,
        steps,
        options=LoopOptions(chunk=4),
        return_carry=True,
    )


def _params(inner=(), first=0, levels=None):
    levels = sensing_levels() if levels is None else jnp.asarray(levels, jnp.float32)
    key = jnp.asarray(base_key(0, CFG.seed, 1))
    return (inner, key, jnp.asarray(first, jnp.uint32), levels)


@pytest.fixture(scope="module")
def clean():
    return simulate(CFG)


def test_level_zero_is_bit_identical_to_no_perturbation(clean):
    # Every level 0: no wrapper at all, and the run's identity is the old one.
    zero = _cfg(pos_noise=0.0, delay=0, dropout=0.0, actuation=0.0, wind=0.0)
    controller, _ = make_controller(zero, get_scenario("basic"))
    assert not isinstance(controller, Perturbed | Disturbed)
    assert run_identity(zero) == run_identity(CFG)
    got = simulate(zero)
    np.testing.assert_array_equal(got.trajectory.pos, clean.trajectory.pos)
    assert got.summary() == clean.summary()
    # The wrappers themselves at level 0 change nothing either, to the bit.
    inner, params = make_controller(CFG, get_scenario("basic"))
    wrapped = Disturbed(Perturbed(inner, Perturbation()), 0.0, CFG.plant.amax, CFG.plant.control_dt)
    traj, _ = _run(wrapped, _params(_params(params), levels=[0.0, 0.0]))
    np.testing.assert_array_equal(traj.pos, clean.trajectory.pos)
    np.testing.assert_array_equal(traj.acc, clean.trajectory.acc)


def test_perturbed_run_is_seeded_alone_or_in_a_batch():
    cfg = _cfg(pos_noise=0.3, vel_noise=0.3, dropout=0.2, delay=1, actuation=0.1, wind=0.2)
    batch = simulate(cfg).trajectory
    again = simulate(cfg).trajectory
    np.testing.assert_array_equal(batch.pos, again.pos)
    alone = simulate(dataclasses.replace(cfg, runs=1, first_run=2)).trajectory
    np.testing.assert_allclose(alone.pos[0], batch.pos[2], rtol=0, atol=1e-5)
    # Another perturbation seed gives another run from the same initial state.
    other = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, seed=1))
    moved = simulate(other).trajectory
    np.testing.assert_array_equal(moved.pos[:, 0], batch.pos[:, 0])
    assert np.abs(moved.pos[:, -1] - batch.pos[:, -1]).max() > 1e-3


def test_metrics_read_the_true_state(clean):
    cfg = _cfg(pos_noise=0.5, vel_noise=0.5, dropout=0.3, delay=2)
    got = simulate(cfg)
    traj = got.trajectory
    # The recorded states are the plant's under the recorded commands (not what the
    # controller saw): replay the accelerations from the initial state.
    plant = make_plant(cfg.plant, 2)
    state = initial_state(cfg)
    for k in range(STEPS):
        state, _, _ = plant.advance(state, jnp.asarray(traj.acc[:, k]))
        np.testing.assert_allclose(traj.pos[:, (k + 1) * 3], state.pos, rtol=0, atol=1e-5)
    # ... and the metrics are those of that trajectory.
    assert got.summary()["min_distance"] == pytest.approx(
        float(
            min(
                np.linalg.norm(p[:, None] - p[None], axis=-1)[~np.eye(8, dtype=bool)].min()
                for p in traj.pos[:, ::3].reshape(-1, 8, 2)
            )
        ),
        rel=1e-5,
    )


@pytest.mark.parametrize("mode", ["views", "broadcast"])
def test_delay_k_at_step_t_sees_the_state_of_step_t_minus_k(mode):
    for k in (1, 3):
        controller = Perturbed(Probe(), Perturbation(delay=k, mode=mode))
        traj, carry = _run(controller, _params())
        seen = np.asarray(carry[0])  # what the last control step (STEPS - 1) saw
        np.testing.assert_array_equal(seen, traj.pos[:, (STEPS - 1 - k) * 3])
    # In the first k steps the controller sees the initial state.
    controller = Perturbed(Probe(), Perturbation(delay=3, mode=mode))
    traj, carry = _run(controller, _params(), steps=2)
    np.testing.assert_array_equal(np.asarray(carry[0]), traj.pos[:, 0])


def _views(pos_noise=0.0, dropout=0.0, **kw):
    """One control step's local views of CFG's initial state: ``(B, n, V+1, d)``."""
    controller = Perturbed(Probe(), Perturbation(sensing=True, **kw))
    params = _params(levels=[pos_noise, 0.0, dropout])
    state = initial_state(CFG)
    carry = controller.init(params, state)
    _, carry = jax.jit(controller.step)(params, state, carry)
    b, n, _ = state.pos.shape
    return np.asarray(carry[0]).reshape(b, n, -1, 2), np.asarray(state.pos)


def test_dropout_never_removes_the_agent_itself():
    views, pos = _views(dropout=0.9, pos_noise=0.1)
    np.testing.assert_array_equal(views[:, :, 0], pos)  # each view's row 0: itself, exact
    gone = np.linalg.norm(views[:, :, 1:] - pos[:, :, None], axis=-1) > FAR / 2
    assert 0.8 < gone.mean() < 0.97  # 168 draws of p = 0.9
    # Dropped neighbours are beyond every real one, each at its own distance.
    d = np.linalg.norm(views[:, :, 1:] - pos[:, :, None], axis=-1)
    assert (d[~gone] < 100).all()
    for i in np.ndindex(gone.shape[:2]):
        far = d[i][gone[i]]
        assert len(set(far.round(3))) == len(far)


def test_noise_is_per_observer_and_neighbour():
    views, pos = _views(pos_noise=0.2, view=7)
    # Every view holds all 8 agents here; observer i's copy of agent j minus the truth.
    errs = {}
    for b, i in np.ndindex(views.shape[:2]):
        for row in views[b, i, 1:]:
            j = int(np.argmin(np.linalg.norm(pos[b] - row, axis=-1)))
            errs[(b, i, j)] = row - pos[b, j]
    e = np.array(list(errs.values()))
    assert len(errs) == 3 * 8 * 7
    assert e.std() == pytest.approx(0.2, rel=0.15)
    # Two observers of one agent see it with different errors.
    assert not np.allclose(errs[(0, 0, 1)], errs[(0, 2, 1)])


def test_wind_is_not_capped_by_the_acceleration_bound():
    amax = CFG.plant.amax
    controller = Disturbed(Probe(), 0.0, amax, CFG.plant.control_dt)
    traj, _ = _run(controller, _params(levels=[0.0, 2.0]), steps=2)
    a = np.linalg.norm(traj.acc, axis=-1)
    np.testing.assert_allclose(a, 2.0 * amax, rtol=1e-5)
    # One uniform field per flock: every agent of a flock gets the same push.
    np.testing.assert_allclose(traj.acc, np.broadcast_to(traj.acc[:, :, :1], traj.acc.shape))
    assert np.abs(traj.acc[0, 0, 0] - traj.acc[1, 0, 0]).max() > 1e-3


def test_actuation_noise_has_its_sd():
    amax = CFG.plant.amax
    controller = Disturbed(Probe(), 0.0, amax, CFG.plant.control_dt)
    traj, _ = _run(controller, _params(levels=[0.2, 0.0]))
    assert traj.acc.std() == pytest.approx(0.2 * amax, rel=0.15)


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [
        ("pos_noise", -0.1, "perturb.pos_noise must be in [0, 1000]"),
        ("vel_noise", float("nan"), "perturb.vel_noise"),
        ("dropout", 1.0, "perturb.dropout must be in [0, 1)"),
        ("delay", -1, "perturb.delay must be in [0, 1000]"),
        ("delay", 1.5, "perturb.delay"),
        ("view", 0, "perturb.view must be in [1, 64]"),
        ("wind", 1e9, "perturb.wind"),
        ("seed", -3, "perturb.seed"),
        ("hazards", "maybe", "perturb.hazards"),
    ],
)
def test_bad_perturb_values_are_refused_on_one_line(tmp_path, capsys, field, value, needle):
    argv = ["simulate", "basic", "--set", f"perturb.{field}={value}", "--quiet"]
    rc = main([*argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("neuroflock: error: "), err
    assert needle in err[0], err[0]
    assert not (tmp_path / "o").exists()


def test_wind_on_the_quadrotor_is_refused():
    cfg = dataclasses.replace(
        _cfg(wind=0.1),
        scenario=ScenarioConfig(name="basic3d", agents=4),
        plant=dataclasses.replace(CFG.plant, kind="quadrotor"),
    )
    with pytest.raises(ConfigError, match="point-mass plant only"):
        simulate(cfg)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("noise", "KIND=L1,L2"),
        ("gust=0,1", "KIND one of noise, delay"),
        ("noise=a,b", "must be numbers"),
        ("delay=0,1.5", "whole control steps"),
        ("delay+predict=2.5", "whole control steps"),
        ("noise=", "at least one level"),
    ],
)
def test_bad_sweeps_are_refused(text, needle):
    with pytest.raises(ConfigError, match=re.escape(needle)):
        parse_sweep(text)


def test_compensated_sweeps_set_the_level_and_their_compensation():
    from neuroflock.workflows.robustness import perturbed

    assert parse_sweep("delay+predict=2,4") == ("delay+predict", [2.0, 4.0])
    q = perturbed(CFG, "delay+predict", 2.0).perturb
    assert (q.delay, q.predict, q.observer) == (2, "constant_velocity", 0.0)
    assert isinstance(q.delay, int)
    q = perturbed(CFG, "wind+observer", 0.3).perturb
    assert (q.wind, q.observer, q.predict) == (0.3, 0.5, "none")
    # The plain kinds leave the compensation off.
    q = perturbed(CFG, "delay", 2.0).perturb
    assert (q.delay, q.predict, q.observer) == (2, "none", 0.0)


def test_sweep_writes_rows_and_resumes(tmp_path, monkeypatch):
    from neuroflock.workflows.evaluate import ControllerSpec

    cfg = dataclasses.replace(CFG, runs=1, time=1.5)
    specs = [ControllerSpec("reynolds")]
    rows = perturb_sweep(cfg, specs, "dropout", [0.0, 0.5], tmp_path)
    assert [r["level"] for r in rows] == [0.0, 0.5]
    assert (tmp_path / "robustness_dropout.png").stat().st_size > 0
    table = json.loads((tmp_path / "robustness_dropout.json").read_text())
    assert table["fields"] == ["dropout"] and len(table["rows"]) == 2
    assert "| 0.5 | reynolds | 1 |" in (tmp_path / "robustness_dropout.md").read_text()
    # Rerun: nothing is simulated again; a changed config is.
    calls = []
    real = robustness.simulate
    monkeypatch.setattr(robustness, "simulate", lambda c, **k: calls.append(c) or real(c, **k))
    assert perturb_sweep(cfg, specs, "dropout", [0.0, 0.5], tmp_path) == rows
    assert calls == []
    perturb_sweep(dataclasses.replace(cfg, seed=6), specs, "dropout", [0.5], tmp_path)
    assert len(calls) == 1
    # Another kind into the same folder reuses the level-0 row, runs its own level.
    perturb_sweep(cfg, specs, "delay", [0, 2], tmp_path)
    assert len(calls) == 2 and calls[-1].perturb.delay == 2


def test_sweep_row_of_a_model_given_new_weights_is_recomputed(tmp_path, monkeypatch):
    import shutil

    from neuroflock.learning.modelio import shipped_models
    from neuroflock.workflows.evaluate import ControllerSpec

    shipped = shipped_models()
    folder = tmp_path / "model"
    shutil.copytree(shipped["basic-dnn"], folder)
    cfg = dataclasses.replace(CFG, runs=1, time=0.9)
    specs = [ControllerSpec("dnc", model=str(folder))]
    calls = []
    real = robustness.simulate
    monkeypatch.setattr(robustness, "simulate", lambda c, **k: calls.append(c) or real(c, **k))
    perturb_sweep(cfg, specs, "noise", [0.1], tmp_path / "out")
    perturb_sweep(cfg, specs, "noise", [0.1], tmp_path / "out")
    assert len(calls) == 1
    # The same folder name and config, other weights: the stored row is not theirs.
    shutil.rmtree(folder)
    shutil.copytree(shipped["basic-dnn-robust"], folder)
    perturb_sweep(cfg, specs, "noise", [0.1], tmp_path / "out")
    assert len(calls) == 2


def test_dagger_learner_is_trained_on_what_it_sensed():
    from neuroflock.controllers.dnc import make_dnc
    from neuroflock.controllers.perturb import observed_features
    from neuroflock.learning.modelio import load_model, shipped_models

    model = load_model(shipped_models()["basic-dnn"])
    cfg = dataclasses.replace(CFG, scenario=ScenarioConfig(name="basic", agents=10))
    dnc, params = make_dnc(model, get_scenario("basic"), cfg.plant.amax)
    state = initial_state(cfg)
    clean = np.asarray(dnc.features(state))
    # No noise: the learner's features are the true state's (delay 0 at step 0).
    quiet = Perturbed(dnc, Perturbation(delay=2))
    qp = _params(params)
    got = observed_features(quiet, qp, state, quiet.init(qp, state))
    np.testing.assert_array_equal(np.asarray(got), clean)
    # Noisy views: the agent's own slot is exact, its neighbours' slots are not.
    noisy = Perturbed(dnc, Perturbation(sensing=True))
    qp = _params(params, levels=[0.3, 0.3, 0.0])
    got = np.asarray(observed_features(noisy, qp, state, noisy.init(qp, state)))
    assert got.shape == clean.shape
    own = slice(0, 4)  # s0: relative position (0) and velocity
    np.testing.assert_allclose(got[..., own], clean[..., own], atol=1e-6)
    assert np.abs(got[..., 4:] - clean[..., 4:]).max() > 0.1
    # ... and they are what its step acts on: the same observation, step by step.
    acc, _ = noisy.step(qp, state, noisy.init(qp, state))
    want = dnc._network(params, jnp.asarray(got), ())[0]
    np.testing.assert_allclose(np.asarray(acc), np.asarray(jnp.clip(want, -9, 9)), atol=2e-5)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("pos_noise", "FIELD=V,FIELD=V"),
        ("gust=1", "unknown config key 'perturb.gust'"),
        ("dropout=2", "perturb.dropout must be in [0, 1)"),
    ],
)
def test_bad_dagger_perturb_is_refused(text, needle):
    from neuroflock.workflows.train.recipe import parse_perturb

    with pytest.raises(ConfigError, match=re.escape(needle)):
        parse_perturb(text)
    assert parse_perturb("pos_noise=0.2,delay=1") == PerturbConfig(pos_noise=0.2, delay=1)


@pytest.mark.parametrize("name", ["dnc:basic-dnn", "dnc:basic-lstm", "dnc:basic-set", "reynolds"])
def test_views_run_only_the_observers_network(name):
    """make_controller gives the DNC (Reynolds) inside noisy views rows = 1 (the
    observer's row is the only one used); its commands and LSTM carry equal computing
    every row's."""
    from neuroflock.controllers.perturb import unwrap

    controller, _, model = name.partition(":")
    cfg = dataclasses.replace(
        CFG,
        scenario=ScenarioConfig(name="basic", agents=10),
        controller=controller,
        model=model,
        perturb=PerturbConfig(pos_noise=0.2, vel_noise=0.2, dropout=0.1),
    )
    ctrl, params = make_controller(cfg, get_scenario("basic"))
    ctrl, _ = unwrap(ctrl, None)
    assert isinstance(ctrl, Perturbed) and ctrl.inner.rows == 1
    full = Perturbed(dataclasses.replace(ctrl.inner, rows=0), ctrl.p)
    state = initial_state(cfg)
    a_carry, b_carry = ctrl.init(params, state), full.init(params, state)
    for _ in range(3):
        a, a_carry = ctrl.step(params, state, a_carry)
        b, b_carry = full.step(params, state, b_carry)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    if name == "dnc:basic-lstm":  # the observer's carry is row 0 of the full one
        np.testing.assert_allclose(
            np.asarray(a_carry[0][0]), np.asarray(b_carry[0][0][:, :1]), rtol=0, atol=1e-6
        )


@pytest.mark.parametrize("scenario", ["obstacles", "predator"])
@pytest.mark.parametrize("encoding", ["relative", "tokens"])
def test_features_of_the_first_rows_are_those_of_every_row(scenario, encoding):
    """encode(rows=q), what a view's observer computes (DNC.rows), is exactly the first q
    rows of every agent's features, world elements included; likewise the kNN."""
    from neuroflock.learning.features import encode
    from neuroflock.spatial.neighbors import knn

    cfg = dataclasses.replace(CFG, scenario=ScenarioConfig(name=scenario, agents=17))
    state, scen = initial_state(cfg), get_scenario(scenario)
    assert np.array_equal(knn(state.pos, 16, 3), knn(state.pos, 16)[:, :3])
    every = encode(state, scen, encoding, 16, 10.0)
    for q in (1, 3):
        first = encode(state, scen, encoding, 16, 10.0, rows=q)
        assert first.shape == (3, q, every.shape[-1])
        assert np.array_equal(np.asarray(first), np.asarray(every[:, :q]))
