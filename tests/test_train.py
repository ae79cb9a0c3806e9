"""Training: split by run, normalisers from training runs only, a learning threshold,
checkpoints that resume to the same result, budgets."""

from __future__ import annotations

import dataclasses
import re
import time

import numpy as np
import pytest

from neuroflock.core.errors import ConfigError
from neuroflock.learning.modelio import load_model
from neuroflock.workflows.train.checkpoint import CHECKPOINT_FILE
from neuroflock.workflows.train.config import TrainConfig
from neuroflock.workflows.train.fit import fit, split_runs

META = {
    "config": {"scenario": {"name": "basic"}, "plant": {"amax": 1.5}},
    "seeds": {"seed": 0, "runs": list(range(8))},
    "encoding": "relative",
}
SMALL = TrainConfig(hidden=32, layers=2, activation="tanh", lr=3e-3, batch=64, patience=1000)


def teacher_data(runs: int = 8, k: int = 30, n: int = 6, f: int = 24, seed: int = 0):
    """A smooth known teacher: y = 1.2 tanh(x A), x ~ N(0, 1), features (R, K, n, F)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(runs, k, n, f)).astype(np.float32)
    a = (rng.normal(size=(f, 2)) / np.sqrt(f)).astype(np.float32)
    return x, (1.2 * np.tanh(x @ a)).astype(np.float32)


def test_split_is_by_run_disjoint_and_seeded():
    train, val = split_runs(100, 0.2, seed=3)
    assert len(val) == 20 and len(train) == 80
    assert set(train) | set(val) == set(range(100)) and not set(train) & set(val)
    again = split_runs(100, 0.2, seed=3)
    assert np.array_equal(again[0], train) and np.array_equal(again[1], val)
    assert not np.array_equal(split_runs(100, 0.2, seed=4)[1], val)
    assert len(split_runs(2, 0.2, 0)[1]) == 1
    with pytest.raises(ConfigError):
        split_runs(1, 0.2, 0)


def test_normalisers_are_fitted_on_training_runs_only():
    x, y = teacher_data()
    x[..., 0] = 0.0  # a constant slot: floored std
    model = fit(x, y, META, dataclasses.replace(SMALL, epochs=1), progress=False)
    train_runs = model.meta["data"]["train_runs"]
    val_runs = model.meta["data"]["val_runs"]
    assert not set(train_runs) & set(val_runs) and len(train_runs) + len(val_runs) == 8
    ref = x[train_runs].reshape(-1, 24)
    np.testing.assert_allclose(model.x_norm.mean, ref.mean(0), atol=1e-5)
    np.testing.assert_allclose(model.x_norm.std[1:], ref.std(0)[1:], rtol=1e-4)
    assert model.x_norm.std[0] == np.float32(1e-3)
    # Fitting on all runs would differ: the validation runs really are left out.
    assert np.max(np.abs(x.reshape(-1, 24).mean(0) - model.x_norm.mean)) > 1e-4
    np.testing.assert_allclose(model.y_norm.mean, y[train_runs].reshape(-1, 2).mean(0), atol=1e-5)


def test_small_dnn_fits_a_known_teacher_within_seconds():
    """Learning threshold: validation MSE (normalised) below 0.01 in 60 epochs."""
    x, y = teacher_data()
    t0 = time.perf_counter()
    model = fit(x, y, META, dataclasses.replace(SMALL, epochs=60), progress=False)
    m = model.meta["metrics"]
    assert time.perf_counter() - t0 < 30
    assert m["val_loss"] < 0.01, m
    # The first epoch's loss is far above the threshold: the test can fail.
    assert model.meta["history"][0][2] > 0.1


def test_lstm_learns_a_teacher_that_needs_memory():
    """y_k = x_{k-1}[:2]: a memoryless model cannot beat MSE 1 (normalised); the LSTM does."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(6, 24, 4, 3)).astype(np.float32)
    y = np.zeros((6, 24, 4, 2), np.float32)
    y[:, 1:] = x[:, :-1, :, :2]
    cfg = TrainConfig(
        arch="lstm", hidden=16, layers=1, activation="tanh", window=8, lr=1e-2, batch=64,
        epochs=25, patience=1000,
    )  # fmt: skip
    model = fit(x, y, META, cfg, progress=False)
    m = model.meta["metrics"]
    assert m["val_loss"] < 0.25, m
    assert m["val_mse_stateful"] < 0.25  # run statefully over whole sequences, as deployed


def test_checkpoint_resumes_to_the_uninterrupted_result(tmp_path):
    x, y = teacher_data(runs=4, k=10, n=4)
    cfg = dataclasses.replace(SMALL, epochs=4)
    whole = fit(x, y, META, cfg, tmp_path / "whole", progress=False)
    # Interrupted after 2 epochs, then the same command with the full epoch budget.
    fit(x, y, META, dataclasses.replace(cfg, epochs=2), tmp_path / "split", progress=False)
    assert (tmp_path / "split" / CHECKPOINT_FILE).is_file()
    resumed = fit(x, y, META, cfg, tmp_path / "split", progress=False, require_checkpoint=True)
    assert resumed.meta["metrics"]["epochs"] == 4
    for name, t in whole.tensors.items():
        np.testing.assert_allclose(resumed.tensors[name], t, rtol=1e-6, atol=1e-7)
    h1, h2 = np.array(whole.meta["history"]), np.array(resumed.meta["history"])
    np.testing.assert_allclose(h1[:, 1:3], h2[:, 1:3], rtol=1e-6)
    saved = load_model(tmp_path / "split")
    assert all(np.array_equal(saved.tensors[k], resumed.tensors[k]) for k in saved.tensors)


def test_checkpoint_of_another_config_is_refused(tmp_path):
    x, y = teacher_data(runs=4, k=10, n=4)
    fit(x, y, META, dataclasses.replace(SMALL, epochs=1), tmp_path, progress=False)
    other = dataclasses.replace(SMALL, epochs=1, lr=1e-3)
    with pytest.raises(ConfigError, match="another training config"):
        fit(x, y, META, other, tmp_path, progress=False)
    fit(x, y, META, other, tmp_path, progress=False, fresh=True)
    with pytest.raises(ConfigError, match="no checkpoint"):
        fit(x, y, META, other, tmp_path / "empty", progress=False, require_checkpoint=True)


def test_wall_clock_budget_stops_training():
    x, y = teacher_data(runs=4, k=10, n=4)
    cfg = dataclasses.replace(SMALL, epochs=10_000, budget_minutes=1e-4)
    m = fit(x, y, META, cfg, progress=False).meta["metrics"]
    assert m["stopped"] == "budget" and 1 <= m["epochs"] < 10_000


def test_bad_training_inputs_are_one_line_errors():
    x, y = teacher_data(runs=4, k=10, n=4)
    with pytest.raises(ConfigError, match="must be"):
        fit(x, y[..., :1, :], META, SMALL, progress=False)
    with pytest.raises(ConfigError, match=r"fit\.lr_schedule must be one of constant, cosine"):
        fit(x, y, META, dataclasses.replace(SMALL, lr_schedule="step"), progress=False)
    with pytest.raises(ConfigError, match="window"):
        fit(x, y, META, TrainConfig(arch="lstm", window=50), progress=False)


class _TeacherData:
    """A dataset stand-in for DAgger: 3 runs of the known teacher, basic config, seed 5.

    ``k`` control steps of ``agents`` agents (the config's 1.5 time units are 5 control
    steps: where CMPC really flies the config, ``k`` must be 5).
    """

    def __init__(self, agents: int, k: int):
        from neuroflock.core.config import RunConfig, ScenarioConfig

        self.config = RunConfig(scenario=ScenarioConfig(agents=agents), runs=3, time=1.5, seed=5)
        self.features, self.labels = teacher_data(runs=3, k=k, n=agents)
        self.meta = {**META, "seeds": {"seed": 5, "runs": [0, 1, 2]}}
        self.encoding = "relative"


@pytest.mark.slow
def test_dagger_labels_the_learners_states_with_cmpc(tmp_path):
    """One DAgger round: new runs (new seeds) flown by the DNC, labelled by CMPC."""
    from neuroflock.controllers import make_controller
    from neuroflock.learning.features import encode
    from neuroflock.scenarios import get_scenario, initial_state
    from neuroflock.workflows.dagger import dagger, rollout_and_label

    d = _TeacherData(agents=7, k=5)
    model = fit(d.features, d.labels, d.meta, dataclasses.replace(SMALL, epochs=2), progress=False)
    cfg = dataclasses.replace(d.config, runs=2, first_run=3, controller="cmpc")
    feats, labels, err = rollout_and_label(model, cfg)
    assert feats.shape == (2, 5, 7, 24) and labels.shape == (2, 5, 7, 2) and err > 0
    # Step 0 is the initial state: CMPC's first action there is the label.
    scen = get_scenario("basic")
    state = initial_state(cfg)
    cmpc, params = make_controller(cfg, scen)
    acc, _ = cmpc.step(params, state, cmpc.init(params, state))
    norm = np.linalg.norm(np.asarray(acc), axis=-1, keepdims=True)
    want = np.where(norm > 1.5, np.asarray(acc) * 1.5 / norm, np.asarray(acc))
    np.testing.assert_allclose(labels[:, 0], want, atol=1e-4)
    np.testing.assert_allclose(feats[:, 0], np.asarray(encode(state, scen)), atol=1e-5)
    small = dataclasses.replace(SMALL, epochs=2)
    final = dagger(model, d, small, tmp_path, rounds=1, runs=2, progress=False)
    data = final.meta["data"]
    assert data["seeds"]["runs"] == [0, 1, 2, 3, 4] and data["runs"] == 5
    assert not set(data["train_runs"]) & set(data["val_runs"])
    assert final.meta["dagger"][0]["new_runs"] == [3, 4]
    assert load_model(tmp_path).meta["dagger"] == final.meta["dagger"]


def test_dagger_rounds_are_kept_and_resumed(tmp_path, monkeypatch):
    """A DAgger run killed after round 2 goes on from its files to the same model."""
    from neuroflock.workflows import dagger as dg

    calls = []

    def fake_rollout(model, cfg):
        # Stand-in for CMPC: the known teacher on fresh inputs seeded by the new runs.
        calls.append(cfg.first_run)
        x, y = teacher_data(runs=cfg.runs, k=30, n=6, seed=cfg.first_run)
        return x, y, float(cfg.first_run)

    monkeypatch.setattr(dg, "rollout_and_label", fake_rollout)
    d = _TeacherData(agents=6, k=30)
    cfg = dataclasses.replace(SMALL, epochs=2)
    base = fit(d.features, d.labels, d.meta, cfg, progress=False)
    whole = dg.dagger(base, d, cfg, tmp_path / "a", rounds=3, runs=2, progress=False)
    assert calls == [3, 5, 7]
    # The "killed" run: 2 rounds kept, then asked for 3.
    calls.clear()
    dg.dagger(base, d, cfg, tmp_path / "b", rounds=2, runs=2, progress=False)
    assert (tmp_path / "b/dagger/round-002/round.json").is_file()
    resumed = dg.dagger(base, d, cfg, tmp_path / "b", rounds=3, runs=2, progress=False)
    assert calls == [3, 5, 7]  # rounds 1 and 2 were read back, not flown again

    def record(m):  # a round's record but its wall time
        return [{k: v for k, v in e.items() if k != "wall_seconds"} for e in m.meta["dagger"]]

    assert record(resumed) == record(whole)
    for name, w in whole.tensors.items():
        np.testing.assert_array_equal(resumed.tensors[name], w)
    assert resumed.meta["data"]["train_runs"] == whole.meta["data"]["train_runs"]
    # Rounds of another retraining config are refused, --fresh discards them.
    other = dataclasses.replace(cfg, lr=1e-3)
    with pytest.raises(ConfigError, match="another base model or training config"):
        dg.dagger(base, d, other, tmp_path / "b", rounds=1, runs=2, progress=False)
    calls.clear()
    dg.dagger(base, d, other, tmp_path / "b", rounds=1, runs=2, progress=False, fresh=True)
    assert calls == [3] and not (tmp_path / "b/dagger/round-002").exists()


def test_split_flocks_makes_runs_of_n_agents():
    from neuroflock.workflows.dagger import split_flocks

    # (B=2, K=3, 3 n = 12, F=2): value = 100 b + 10 k + agent, feature 1 the same + 0.5.
    b, k, a = np.meshgrid(np.arange(2), np.arange(3), np.arange(12), indexing="ij")
    x = np.stack([100 * b + 10 * k + a, 100 * b + 10 * k + a + 0.5], -1).astype(np.float32)
    out = split_flocks(x, 4)
    assert out.shape == (6, 3, 4, 2)
    # Row 3 g + ... : flock b = row // 3, agents 4 (row % 3) .. + 3, every step kept.
    for row in range(6):
        fb, g = divmod(row, 3)
        np.testing.assert_array_equal(out[row, :, :, 0], x[fb, :, 4 * g : 4 * g + 4, 0])
    np.testing.assert_array_equal(out[..., 1], out[..., 0] + 0.5)


def test_dagger_flies_larger_flocks_as_runs_of_n(tmp_path, monkeypatch):
    """--dagger-agents: a round at N = 3 n flies runs n / N flocks, each joining the data
    as N / n runs; kept rounds of another size are refused, bad sizes say why."""
    from neuroflock.workflows import dagger as dg
    from neuroflock.workflows.train.recipe import parse_agents as parse_dagger_agents

    flown = []

    def fake_rollout(model, cfg):
        flown.append((cfg.first_run, cfg.runs, cfg.scenario.agents))
        x, y = teacher_data(runs=cfg.runs, k=30, n=cfg.scenario.agents, seed=cfg.first_run)
        return x, y, 0.0

    monkeypatch.setattr(dg, "rollout_and_label", fake_rollout)
    d = _TeacherData(agents=6, k=30)
    cfg = dataclasses.replace(SMALL, epochs=1)
    base = fit(d.features, d.labels, d.meta, cfg, progress=False)
    sizes = parse_dagger_agents("6x1,18x2", 3)
    assert sizes == (6, 18, 18)
    m = dg.dagger(base, d, cfg, tmp_path / "a", rounds=3, runs=3, progress=False, agents=sizes)
    # 3 runs of 6; then 1 flock of 18 (3 * 6 / 18) = 3 runs of 6 agents, twice.
    assert flown == [(3, 3, 6), (6, 1, 18), (7, 1, 18)]
    data = m.meta["data"]
    assert data["seeds"]["runs"] == list(range(8))  # the flocks flown, for check_seeds
    rows = sorted(data["train_runs"] + data["val_runs"])
    assert rows == list(range(3 + 3 + 3 + 3))  # 3 dataset runs + 9 runs of 6 agents
    assert [e.get("agents") for e in m.meta["dagger"]] == [None, 18, 18]
    assert [e["new_runs"] for e in m.meta["dagger"]] == [[3, 5], [6, 6], [7, 7]]
    # The rows of round 2 are flock 6's agents 0-5, 6-11, 12-17.
    with np.load(tmp_path / "a/dagger/round-002/data.npz") as z:
        want, _ = teacher_data(runs=1, k=30, n=18, seed=6)
        np.testing.assert_array_equal(z["features"], dg.split_flocks(want, 6))
    # The same rounds asked at another size: refused; extended at the same: reused.
    with pytest.raises(ConfigError, match="flew 18 agents, this run asks for 6"):
        dg.dagger(base, d, cfg, tmp_path / "a", rounds=3, runs=3, progress=False)
    flown.clear()
    dg.dagger(
        base, d, cfg, tmp_path / "a", rounds=4, runs=3, progress=False, agents=(6, 18, 18, 12)
    )
    assert flown == [(8, 2, 12)]  # round(3 * 6 / 12) = 2 flocks of 12
    with pytest.raises(ConfigError, match="multiple of the dataset's 6 agents, got 20"):
        dg.dagger(base, d, cfg, None, rounds=1, runs=3, progress=False, agents=20)
    with pytest.raises(ConfigError, match=r"gives 2 rounds, dagger\.rounds is 3"):
        parse_dagger_agents("6x2", 3)
    with pytest.raises(ConfigError, match="takes N or NxR"):
        parse_dagger_agents("6x", 1)


def test_lstm_minibatch_counts_samples_not_windows():
    """batch 500 means 500 (state, action) samples per step for both architectures."""
    x, y = teacher_data(runs=4, k=16, n=4)
    base = dict(hidden=8, layers=1, activation="tanh", epochs=1, patience=1000)
    dnn = fit(x, y, META, TrainConfig(batch=16, **base), progress=False)
    lstm = fit(x, y, META, TrainConfig(arch="lstm", window=4, batch=16, **base), progress=False)
    # 3 training runs x 16 steps x 4 agents = 192 samples -> 12 steps of 16 samples;
    # the LSTM: 3 runs x 4 agents x 3 windows of 4 = 36 windows -> 9 steps of 4 windows.
    assert dnn.meta["metrics"]["steps_per_epoch"] == 192 // 16
    assert lstm.meta["metrics"]["steps_per_epoch"] == 36 // 4


def test_dagger_round_cost_does_not_grow(tmp_path, monkeypatch):
    """With epoch_steps every retraining takes the same number of optimiser steps,
    however much data the rounds have gathered; without it the steps grow per round."""
    from neuroflock.workflows import dagger as dg

    def fake_rollout(model, cfg):
        x, y = teacher_data(runs=cfg.runs, k=30, n=6, seed=cfg.first_run)
        return x, y, 0.0

    monkeypatch.setattr(dg, "rollout_and_label", fake_rollout)
    d = _TeacherData(agents=6, k=30)
    steps = {}
    for name, epoch_steps in (("fixed", 3), ("pass", 0)):
        cfg = dataclasses.replace(SMALL, epochs=2, patience=10, epoch_steps=epoch_steps)
        base = fit(d.features, d.labels, d.meta, cfg, progress=False)
        final = dg.dagger(base, d, cfg, tmp_path / name, rounds=5, runs=4, progress=False)
        steps[name] = [e["optimizer_steps"] for e in final.meta["dagger"]]
    assert steps["fixed"] == [6] * 5  # 2 epochs x 3 steps, round 1 as round 5
    assert steps["pass"][4] > steps["pass"][0]


def test_weighted_loss_is_the_weighted_mean_of_per_sample_errors():
    from neuroflock.learning import models
    from neuroflock.workflows.train.epoch import _loss

    spec = SMALL.spec(24, 2)
    params = models.init_params(spec, 0)
    x, y = (a.reshape(-1, a.shape[-1])[:40] for a in teacher_data())
    err = ((np.asarray(models.apply(spec, params, x)) - y) ** 2).mean(-1)
    np.testing.assert_allclose(_loss(spec, params, x, y), err.mean(), rtol=1e-5)
    np.testing.assert_allclose(_loss(spec, params, x, y, np.ones(40)), err.mean(), rtol=1e-5)
    w = np.ones(40, np.float32)
    w[7] = 11.0  # one sample counted 11 times
    want = (err.sum() + 10 * err[7]) / 50
    np.testing.assert_allclose(_loss(spec, params, x, y, w), want, rtol=1e-5)
    assert abs(want - err.mean()) > 1e-3 * err.mean()  # the weight changes the loss


def test_hazard_weighting_needs_a_hazard_and_stays_out_of_old_identities():
    from neuroflock.workflows.train.config import config_identity

    x, y = teacher_data()
    cfg = dataclasses.replace(SMALL, epochs=1, hazard_weight=5.0)
    with pytest.raises(ConfigError, match="'basic' has none"):
        fit(x, y, META, cfg, progress=False)
    with pytest.raises(
        ConfigError, match=re.escape("hazard.weight must be in [0, 1e+06], got -1.0")
    ):
        fit(x, y, META, dataclasses.replace(cfg, hazard_weight=-1.0), progress=False)
    with pytest.raises(
        ConfigError, match=re.escape("hazard.radius must be in (0, 1e+06], got 0.0")
    ):
        fit(x, y, META, dataclasses.replace(cfg, hazard_radius=0.0), progress=False)
    # Off, the new fields are not part of a run's identity (models trained before they
    # existed still resume); on, they are.
    assert "hazard_weight" not in config_identity(SMALL)
    assert config_identity(cfg)["hazard_weight"] == 5.0


def test_pair_weights_read_the_nearest_neighbour_in_every_layout():
    # Slot layouts: the nearest neighbour is slot 1 (absolute: minus slot 0, the agent);
    # the token layout: token 0. Weights add to the hazard weight where both apply.
    from neuroflock.learning.features import feature_names, neighbour_distance
    from neuroflock.scenarios import get_scenario
    from neuroflock.workflows.train.fit import _hazard_weights

    scen = get_scenario("predator")
    rng = np.random.default_rng(1)
    for encoding, k in (("relative", 5), ("absolute", 5), ("tokens", 8)):
        names = feature_names(scen, k, encoding)
        x = rng.normal(size=(2, 3, 4, len(names))).astype(np.float32) + 10.0
        first = "t0.p" if encoding == "tokens" else "s1.p"
        ix, iy = names.index(f"{first}x"), names.index(f"{first}y")
        ox = x[..., names.index("s0.px")] if encoding == "absolute" else 0.0
        oy = x[..., names.index("s0.py")] if encoding == "absolute" else 0.0
        off = np.broadcast_to(np.float32([3.0, 4.0]), (2, 3, 4, 2)).copy()  # all 5 away...
        off[1, 2, 3] = [0.6, -0.8]  # ...but run 1, step 2, agent 3: 1 away
        x[..., ix], x[..., iy] = ox + off[..., 0], oy + off[..., 1]
        want = np.where(np.arange(24).reshape(2, 3, 4) == 23, 1.0, 5.0)
        np.testing.assert_allclose(neighbour_distance(x, scen, encoding, k), want, rtol=1e-5)
        if encoding != "relative":
            continue
        x[..., names.index("pred.px") : names.index("pred.px") + 2] = 0.0  # all at the predator
        x[0, 0, 0, names.index("pred.px")] = 50.0  # but agent 0 of run 0 at step 0
        meta = {**META, "config": {"scenario": {"name": "predator"}, "plant": {}}}
        cfg = dataclasses.replace(SMALL, pair_weight=3.0, pair_radius=2.0)
        w, frac = _hazard_weights(x, meta, cfg, "dnn")
        assert w.reshape(2, 3, 4)[1, 2, 3] == 4.0 and np.sum(w != 1.0) == 1
        assert frac == pytest.approx(1 / 24, abs=1e-6)
        both = dataclasses.replace(cfg, hazard_weight=9.0, hazard_radius=1.0)
        w, frac = _hazard_weights(x, meta, both, "dnn")
        w = w.reshape(2, 3, 4)
        assert w[1, 2, 3] == 13.0 and w[0, 0, 0] == 1.0 and w[0, 1, 0] == 10.0
        assert frac == pytest.approx(23 / 24, abs=1e-6)


def test_pair_weighting_is_checked_and_stays_out_of_old_identities():
    from neuroflock.workflows.train.config import check_train_config, config_identity

    with pytest.raises(
        ConfigError, match=re.escape("hazard.pair_weight must be in [0, 1e+06], got -1.0")
    ):
        check_train_config(dataclasses.replace(SMALL, pair_weight=-1.0))
    with pytest.raises(
        ConfigError, match=re.escape("hazard.pair_radius must be in (0, 1e+06], got 0.0")
    ):
        check_train_config(dataclasses.replace(SMALL, pair_weight=1.0, pair_radius=0.0))
    assert "pair_weight" not in config_identity(SMALL)
    assert "pair_radius" not in config_identity(SMALL)
    assert config_identity(dataclasses.replace(SMALL, pair_weight=2.0))["pair_radius"] == 3.0


def test_hazard_weights_count_near_samples_more():
    # Predator layout (28 features): the predator's offset from the agent is 24-25.
    from neuroflock.workflows.train.fit import _hazard_weights

    x = np.random.default_rng(0).normal(size=(2, 3, 4, 28)).astype(np.float32)
    x[..., 24:26] = 0.0
    x[..., 25] = 5.0  # every agent 5 from the predator...
    x[0, :, 0, 25] = 1.0  # ...but agent 0 of run 0 (1 away)
    x[1, 1, 2, 24:26] = [1.2, -1.2]  # and agent 2 of run 1 at step 1 (1.7 away)
    near = np.zeros((2, 3, 4), bool)
    near[0, :, 0] = near[1, 1, 2] = True
    meta = {**META, "config": {"scenario": {"name": "predator"}, "plant": {}}}
    cfg = dataclasses.replace(SMALL, hazard_weight=9.0, hazard_radius=2.0)
    w, frac = _hazard_weights(x, meta, cfg, "dnn")
    np.testing.assert_array_equal(w, np.where(near, 10.0, 1.0).reshape(-1))
    assert frac == pytest.approx(near.mean(), abs=1e-6)
    # The LSTM's layout: one sequence per (run, agent) over the steps.
    w, _ = _hazard_weights(x, meta, cfg, "lstm")
    np.testing.assert_array_equal(w, np.where(near, 10.0, 1.0).transpose(0, 2, 1).reshape(8, 3))
    assert _hazard_weights(x, meta, SMALL, "dnn") == (None, 0.0)


@pytest.mark.parametrize("arch", ["dnn", "lstm"])
def test_hazard_weighted_fit_runs_and_records_its_share(arch):
    x, y = teacher_data(f=28)
    meta = {**META, "config": {"scenario": {"name": "predator"}, "plant": {"amax": 1.5}}}
    cfg = dataclasses.replace(SMALL, arch=arch, epochs=2, hazard_weight=5.0, hazard_radius=1.0)
    m = fit(x, y, meta, cfg, progress=False).meta
    share = float(np.mean(np.linalg.norm(x[m["data"]["train_runs"]][..., 24:26], axis=-1) < 1))
    assert m["metrics"]["hazard_fraction"] == pytest.approx(share, abs=1e-6)
    assert 0.2 < share < 0.6 and np.isfinite(m["metrics"]["val_loss"])
    assert m["training"]["hazard_weight"] == 5.0


def test_dagger_perturbs_the_rounds_it_is_asked_to(tmp_path, monkeypatch):
    """--dagger-perturb: the rounds fly perturbed (every k-th with perturb_every), the
    perturbation is in model.json and in the rounds' fingerprint."""
    from neuroflock.core.config import PerturbConfig
    from neuroflock.workflows import dagger as dg

    flown = []

    def fake_rollout(model, cfg):
        flown.append(cfg.perturb)
        x, y = teacher_data(runs=cfg.runs, k=30, n=6, seed=cfg.first_run)
        return x, y, 0.0

    monkeypatch.setattr(dg, "rollout_and_label", fake_rollout)
    d = _TeacherData(agents=6, k=30)
    cfg = dataclasses.replace(SMALL, epochs=1)
    base = fit(d.features, d.labels, d.meta, cfg, progress=False)
    noisy = PerturbConfig(pos_noise=0.2, delay=1)
    out = dg.dagger(
        base, d, cfg, tmp_path, rounds=3, runs=2, progress=False, perturb=noisy, perturb_every=2
    )
    assert flown == [noisy, PerturbConfig(), noisy]
    assert out.meta["dagger_perturb"]["pos_noise"] == 0.2
    assert out.meta["dagger_perturb"]["every"] == 2
    # Kept rounds of another perturbation are not reused.
    with pytest.raises(ConfigError, match="another base model or training config"):
        dg.dagger(base, d, cfg, tmp_path, rounds=1, runs=2, progress=False, perturb=PerturbConfig())
    with pytest.raises(ConfigError, match="perturb_every must be at least 1"):
        dg.dagger(base, d, cfg, None, rounds=1, runs=2, progress=False, perturb_every=0)
