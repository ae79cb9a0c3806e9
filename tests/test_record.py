"""What a run records: every k-th time step or the final state only, the compile-once
runner, and the trajectory file of a thinned record (issue #26: large flocks)."""

from __future__ import annotations

import dataclasses
import json
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.api import save_result, simulate, trajectory_metrics
from neuroflock.commands.cli import main
from neuroflock.controllers import make_controller
from neuroflock.core.config import (
    RecordConfig,
    RunConfig,
    ScenarioConfig,
    override,
    run_identity,
    to_dict,
)
from neuroflock.core.errors import FileFormatError
from neuroflock.core.io import load_trajectory
from neuroflock.plants import make_plant
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.simulation import _run_chunk, kept_time_steps, make_dynamics, run_closed_loop
from neuroflock.spatial.metrics import PairwiseStream

CFG = RunConfig(scenario=ScenarioConfig(name="predator", agents=6), runs=2, time=3.0, seed=3)
"""10 control steps, 30 time steps, with a predator (its arrays are thinned too)."""


@pytest.fixture(scope="module")
def full():
    return simulate(CFG)


def _with(**record) -> RunConfig:
    return dataclasses.replace(CFG, record=RecordConfig(**record))


@pytest.mark.parametrize("every", [2, 3, 7])
def test_every_kth_time_step_is_the_full_record_thinned(full, every):
    got = simulate(_with(every=every))
    t = got.trajectory.time_steps
    s = CFG.control_steps * CFG.plant.eta
    want_t = sorted({*range(0, s + 1, every), s})
    np.testing.assert_array_equal(t, want_t)
    for k in ("pos", "vel", "pred_pos", "pred_vel"):
        np.testing.assert_array_equal(getattr(got.trajectory, k), getattr(full.trajectory, k)[:, t])
    # Accelerations of the control steps whose first time step is kept.
    starts = [x // 3 for x in t if x % 3 == 0 and x < s]
    np.testing.assert_array_equal(got.trajectory.acc, full.trajectory.acc[:, starts])
    np.testing.assert_array_equal(got.trajectory.acc_steps(), starts)
    assert got.trajectory.control_steps == CFG.control_steps
    # The metrics read every control step whatever is kept: the same to the bit.
    assert got.summary() == full.summary()


def test_final_only_keeps_the_two_ends_and_every_metric(full):
    got = simulate(_with(final_only=True))
    tr = got.trajectory
    assert tr.pos.shape == (2, 2, 6, 2) and tr.acc.shape == (2, 1, 6, 2)
    np.testing.assert_array_equal(tr.time_steps, [0, 30])
    np.testing.assert_array_equal(tr.pos, full.trajectory.pos[:, [0, -1]])
    assert got.summary() == full.summary()
    with pytest.raises(ValueError, match="holds 2 of its 11 control-step states"):
        tr.control_pos()


def test_the_runner_compiles_one_loop_for_any_length():
    """Runs of 5, 64, 70 and 130 control steps share one compiled chunk (the last
    partial chunk is the same loop with fewer live steps), and match a straight scan."""
    cfg = RunConfig(scenario=ScenarioConfig(agents=5), runs=1, time=1.0)
    scen = get_scenario("basic")
    ctrl, params = make_controller(cfg, scen)
    dyn = make_dynamics(make_plant(cfg.plant, 2), scen, 1.25)
    state = initial_state(cfg)
    before = _run_chunk._cache_size()
    trajs = {k: run_closed_loop(ctrl, params, state, dyn, k) for k in (5, 64, 70, 130)}
    assert _run_chunk._cache_size() == before + 1
    for k, tr in trajs.items():
        assert tr.control_steps == k and tr.pos.shape[1] == 3 * k + 1
    np.testing.assert_array_equal(trajs[130].pos[:, :211], trajs[70].pos)
    # The idle steps of a partial chunk change nothing: as a scan of exactly 5 steps
    # (another compiled program, so float32 fusion may move the last bits).
    final, _, outs = _run_chunk(ctrl, dyn, 5, params, state, ctrl.init(params, state))
    np.testing.assert_allclose(np.asarray(final.pos), trajs[5].pos[:, -1], atol=1e-5)
    np.testing.assert_allclose(np.asarray(outs[2]).swapaxes(0, 1), trajs[5].acc, atol=1e-5)
    idle = _run_chunk(ctrl, dyn, 4, params, state, (), jnp.asarray(0, jnp.int32))
    np.testing.assert_array_equal(np.asarray(idle[0].pos), np.asarray(state.pos))


def test_kept_time_steps_always_hold_the_control_steps():
    t = kept_time_steps(4, 3, 5)
    np.testing.assert_array_equal(t, [0, 3, 5, 6, 9, 10, 12])
    with pytest.raises(ValueError, match="keep must be at least 1"):
        run_closed_loop(None, (), initial_state(CFG), None, 3, keep=0)


@pytest.mark.parametrize("record", [{"every": 3}, {"final_only": True}], ids=str)
def test_a_thinned_file_round_trips_and_animates(tmp_path, record):
    res = simulate(_with(**record))
    out = save_result(res, tmp_path / "run")
    traj, config = load_trajectory(out / "trajectories.npz")
    np.testing.assert_array_equal(traj.time_steps, res.trajectory.time_steps)
    np.testing.assert_array_equal(traj.pos, res.trajectory.pos)
    np.testing.assert_array_equal(traj.acc, res.trajectory.acc)
    assert config["record"] == to_dict(res.config.record)
    # Stored, not deflated (float32 states barely compress; benchmarks/cli_sizes.py).
    with zipfile.ZipFile(out / "trajectories.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}
    assert main(["animate", str(out), "--out", str(tmp_path / "a.gif"), "--quiet"]) == 0
    assert (tmp_path / "a.gif").stat().st_size > 0


def _rewrite(src, dst, **arrays):
    """Copy the npz ``src`` to ``dst`` with members replaced by ``arrays``."""
    with np.load(src) as z:
        members = {k: z[k] for k in z.files}
    members.update(arrays)
    np.savez(dst, **members)


@pytest.mark.parametrize(
    ("steps", "needle"),
    [
        ([0, 15, 27, 30], r"time_steps has shape \(4,\), expected \(3,\)"),
        ([15, 0, 30], "time_steps must increase from 0"),
        ([3, 15, 30], "time_steps must increase from 0"),
        ([0, 15, 31], "time_steps must increase from 0 to a multiple of eta"),
        ([0, 16, 30], "acc has 2 control steps, but time_steps keeps 1"),
        ([0.0, 15.0, 30.0], "time_steps has dtype float64"),
    ],
    ids=["length", "order", "start", "end", "acc", "dtype"],
)
def test_a_bad_time_step_record_is_named(tmp_path, steps, needle):
    res = simulate(_with(every=15))  # time steps 0, 15, 30; accelerations of steps 0, 5
    np.testing.assert_array_equal(res.trajectory.time_steps, [0, 15, 30])
    out = save_result(res, tmp_path / "run") / "trajectories.npz"
    _rewrite(out, tmp_path / "bad.npz", time_steps=np.array(steps))
    with pytest.raises(FileFormatError, match=needle):
        load_trajectory(tmp_path / "bad.npz")


def test_the_record_is_no_part_of_a_runs_identity():
    a, b = RunConfig(), RunConfig(record=RecordConfig(every=10, final_only=True))
    assert run_identity(a) == run_identity(b) and to_dict(a) != to_dict(b)
    assert "record" not in json.dumps(run_identity(a))
    # A section added later counts only once it leaves its defaults (older folders match).
    assert "safety" not in run_identity(a)
    assert run_identity(override(a, {"safety.filter": "cbf"}))["safety"]["filter"] == "cbf"


@pytest.mark.parametrize("agents", [6, 300], ids=["dense", "tree"])
def test_pairs_counted_beside_the_loop_equal_those_counted_after_it(agents):
    """simulate counts pairs chunk by chunk in a thread (PairwiseStream); the summary
    and the per-state curves equal compute_metrics of the whole trajectory, to the bit
    (300 agents: the cKDTree path with its subsampled curves and exact-minimum rule)."""
    cfg = RunConfig(scenario=ScenarioConfig(agents=agents), runs=2, time=21.0, seed=5)
    res = simulate(cfg)  # 70 control steps: two chunks, the second partial
    again = trajectory_metrics(res.trajectory, cfg)
    assert res.metrics.summary() == again.summary()
    for k in ("diameter", "components", "vc"):
        np.testing.assert_array_equal(res.metrics.curves[k], again.curves[k])
    np.testing.assert_array_equal(
        res.metrics.per_run["min_distance"], again.per_run["min_distance"]
    )


def test_a_stream_that_misses_states_gives_no_stats():
    stream = PairwiseStream(5, 4, 2.0, 6.0)
    stream.add(0, np.zeros((1, 2, 4, 2)))
    with pytest.raises(ValueError, match="states must come in order: expected 2, got 3"):
        stream.add(3, np.zeros((1, 1, 4, 2)))
    assert stream.result() is None
