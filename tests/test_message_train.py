"""The message model trained by ``neuroflock train --arch message`` (by state, from a
recipe: workflows/train/message.py): seeded, resumable after a phase, replayed from
the recipe its model.json stores, refusing what it does not read, and flown by
``simulate --controller dnc``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from neuroflock.commands.cli import main
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.learning.message import init_params
from neuroflock.learning.modelio import load_model
from neuroflock.workflows.train.message import (
    CHECKPOINT,
    fit_norms,
    fly,
    message_job,
    take,
    train_message,
    train_step,
    train_window_step,
    window_starts,
)
from neuroflock.workflows.train.recipe import Recipe, apply

# 8 agents, 2 CMPC runs of 3 time units (10 control steps each), 6 + 3 steps, 1 round.
TINY = [
    "--arch",
    "message",
    "--set",
    "data.set=scenario.agents=8",
    "--set",
    "data.runs=2",
    "--set",
    "data.time=3",
    "--steps",
    "6",
    "--dagger",
    "1",
    "--dagger-runs",
    "1",
    "--dagger-steps",
    "3",
    "--batch",
    "16",
    "--message-rounds",
    "1",
    "--message-width",
    "4",
    "--hidden",
    "8",
    "--layers",
    "1",
    "--tokens",
    "4",
    "--lr",
    "1e-3",
]
FLAT = {
    "arch.arch": "message",
    "data.set": "scenario.agents=8",
    "data.runs": "2",
    "data.time": "3",
    "fit.steps": "6",
    "dagger.rounds": "1",
    "dagger.runs": "1",
    "dagger.steps": "3",
    "fit.batch": "16",
    "arch.rounds": "1",
    "arch.width": "4",
    "arch.hidden": "8",
    "arch.layers": "1",
    "arch.tokens": "4",
    "fit.lr": "1e-3",
}


def weights(folder: Path) -> dict[str, np.ndarray]:
    return load_file(str(folder / "weights.safetensors"))


def same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One tiny message model trained by the command line."""
    out = tmp_path_factory.mktemp("msg") / "model"
    assert main(["train", *TINY, "--out", str(out), "--quiet"]) == 0
    return out


def test_the_command_writes_a_message_model_with_its_recipe(trained):
    model = load_model(trained)
    assert model.spec.arch == "message"
    assert (model.spec.rounds, model.spec.width, model.spec.hidden, model.spec.tokens) == (
        1,
        4,
        8,
        4,
    )
    doc = json.loads((trained / "model.json").read_text())
    assert doc["recipe"]["arch"]["arch"] == "message"
    assert doc["recipe"]["fit"]["steps"] == 6 and doc["recipe"]["dagger"]["steps"] == 3
    assert doc["data"]["seeds"] == {"seed": 1, "runs": [0, 1, 2], "rule": "initial_state(cfg, run)"}
    assert doc["data"]["agents"] == 8 and doc["training"]["phases_done"] == 2
    assert len(doc["metrics"]["phase_losses"]) == 2
    assert (trained / CHECKPOINT).is_file()


def test_training_is_seeded_and_resumes_after_a_phase_to_the_same_weights(trained, tmp_path):
    job = message_job(apply(Recipe(), FLAT))
    again = tmp_path / "again"
    train_message(job, again)
    assert same(weights(again), weights(trained))
    # Stopped after phase 0 (the fit), then run again: the DAgger round resumes.
    cut = tmp_path / "cut"
    assert train_message(job, cut, stop_after=0) is None
    assert not (cut / "weights.safetensors").exists()
    lines: list[str] = []
    train_message(job, cut, log=lines.append, resume=True)
    assert "resumed after phase 0" in lines
    assert not any(line.startswith("phase 0") for line in lines)
    assert same(weights(cut), weights(trained))
    # Another seed gives other weights (the comparison can fail).
    other = message_job(apply(Recipe(), {**FLAT, "fit.seed": "1", "dagger.rounds": "0"}))
    train_message(other, tmp_path / "other")
    assert not same(weights(tmp_path / "other"), weights(trained))


def test_the_recipe_in_model_json_replays_to_the_same_weights(trained, tmp_path):
    out = tmp_path / "replay"
    assert main(["train", "--recipe", str(trained), "--out", str(out), "--quiet"]) == 0
    assert same(weights(out), weights(trained))


def test_a_checkpoint_of_another_recipe_is_refused_unless_fresh(trained, tmp_path, capsys):
    out = tmp_path / "m"
    out.mkdir()
    (out / CHECKPOINT).write_bytes((trained / CHECKPOINT).read_bytes())
    argv = ["train", *TINY, "--set", "fit.seed=3", "--dagger", "0", "--out", str(out), "--quiet"]
    assert main(argv) == 2
    assert "checkpoint of another recipe: --fresh discards it" in capsys.readouterr().err
    assert main([*argv, "--fresh"]) == 0
    assert load_model(out).meta["recipe"]["fit"]["seed"] == 3
    empty = tmp_path / "empty"
    assert main(["train", *TINY, "--out", str(empty), "--resume", "--quiet"]) == 2
    assert "has no message checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--window", "8"], "arch.window: not read by the message arch"),
        (["DATA"], "data.path: not read by the message arch"),
        (["--epochs", "5"], "fit.epochs: not read by the message arch"),
        (["--dagger-epochs", "2"], "dagger.epochs: not read by the message arch"),
        (["--pair-weight", "1"], "hazard.pair_weight: not read by the message arch"),
        (["--dagger-perturb", "pos_noise=0.1"], "dagger.perturb: not read by the message arch"),
        (["--activation", "tanh"], "arch message takes relu only"),
        (["--encoding", "relative"], "arch message takes token features"),
        (["--hazard-weight", "2"], "hazard.weight needs a predator; scenario 'basic' has none"),
    ],
)
def test_what_the_message_trainer_does_not_read_is_refused(extra, message, tmp_path, capsys):
    argv = ["train", *TINY, *extra, "--out", str(tmp_path / "m")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m").exists()


def test_message_fields_for_another_arch_are_refused():
    want = re.escape("arch.rounds, fit.steps: the message arch's fields; add --arch message")
    with pytest.raises(ConfigError, match=want):
        apply(Recipe(), {"arch.rounds": "3", "fit.steps": "10"})


def test_the_trained_folder_flies_as_a_dnc(trained, tmp_path, capsys):
    out = tmp_path / "sim"
    argv = ["simulate", "basic", "--controller", "dnc", "--model", str(trained)]
    argv += ["--agents", "8", "--time", "2", "--out", str(out), "--quiet"]
    assert main(argv) == 0, capsys.readouterr().err
    assert any(out.iterdir())


def carry_job(window: int):
    return message_job(apply(Recipe(), {**FLAT, "arch.carry": "true", "arch.window": str(window)}))


def test_a_model_with_a_carry_trains_through_windows_of_consecutive_steps(tmp_path):
    """Trained through windows of 4 control steps; the DAgger round flies the learner
    with its carry."""
    job = carry_job(4)
    assert job.window == 4 and job.windows_per_step == 1  # 16 // (8 agents x 4)
    lines: list[str] = []
    model = train_message(job, tmp_path / "carry", log=lines.append)
    assert model.spec.carry and load_model(tmp_path / "carry").spec.carry
    assert model.meta["recipe"]["arch"]["window"] == 4
    assert np.isfinite(model.meta["metrics"]["phase_losses"]).all()
    assert any("flew 1 flocks from run 2" in line for line in lines)


def test_windows_follow_one_flight_step_by_step():
    """Every window's rows are consecutive control steps of one flight: each next
    state is at most vmax x control_dt (+ round-off) from the one before, while the
    flights of a phase start apart; a window never runs past its flight's end."""
    job = carry_job(4)
    states, _ = fly(job.cfg, None, None, 2, 0)
    starts, strides = window_starts(job, 2 * job.cfg.control_steps)
    assert starts.shape == (2 * (job.cfg.control_steps - 3),) and set(strides) == {2}
    pos = np.asarray(states.pos)
    reach = job.cfg.plant.vmax * job.cfg.plant.control_dt + 1e-5
    for a, b in zip(starts, strides, strict=True):
        rows = a + b * np.arange(4)
        assert rows[-1] < pos.shape[0]
        assert np.max(np.linalg.norm(np.diff(pos[rows], axis=0), axis=-1)) <= reach
    assert np.max(np.linalg.norm(pos[1] - pos[0], axis=-1)) > reach  # two flights
    with pytest.raises(FileFormatError, match="not whole flights"):
        window_starts(job, 2 * job.cfg.control_steps + 1)


def test_the_carry_gets_a_gradient_only_through_a_window():
    """The carry's output layer (``keep``) acts on the loss only through the next
    step's input: zero gradient at window 1 (the carry zero in the loss), not at 4."""
    job = carry_job(4)
    states, labels = fly(job.cfg, None, None, 1, 0)
    norms = fit_norms(job.ctrl, states, labels, 1e-3)
    net = init_params(job.ctrl.spec, 0)
    opt = job.hyper.optimizer().init(net)
    rows = np.arange(4)[:, None]
    one = take(states, rows[:1, 0]), jnp.asarray(labels[rows[:1, 0]])
    moved, _, _ = train_step(job.ctrl, job.hyper, net, opt, norms, *one)
    assert np.array_equal(moved["keep"][0]["kernel"], net["keep"][0]["kernel"])
    win = take(states, rows), jnp.asarray(labels[rows])
    moved, _, loss = train_window_step(job.ctrl, job.hyper, net, opt, norms, *win)
    assert np.isfinite(float(loss))
    assert not np.array_equal(moved["keep"][0]["kernel"], net["keep"][0]["kernel"])


def test_a_window_longer_than_a_flight_is_refused():
    with pytest.raises(ConfigError, match=re.escape("arch.window 11 is longer than a flight")):
        carry_job(11)


@pytest.mark.slow
def test_a_training_killed_mid_phase_resumes_to_the_uninterrupted_weights(tmp_path):
    """SIGKILL during the DAgger round: the checkpoint of phase 0 is whole (written to
    a temporary file, then renamed) and the rerun ends on the weights of one run."""
    import os
    import signal
    import subprocess
    import sys
    import time

    argv = [*TINY, "--dagger-steps", "4000"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    cmd = [sys.executable, "-c", "from neuroflock.commands.cli import main; main()", "train"]
    log = tmp_path / "log"
    with log.open("w") as fh:
        proc = subprocess.Popen([*cmd, *argv, "--out", str(tmp_path / "k")], stderr=fh, env=env)
        deadline = time.monotonic() + 240
        while "phase 1:" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert "phase 1:" in log.read_text() and not (tmp_path / "k" / "weights.safetensors").exists()
    assert main(["train", *argv, "--out", str(tmp_path / "k"), "--quiet"]) == 0
    assert main(["train", *argv, "--out", str(tmp_path / "one"), "--quiet"]) == 0
    assert same(weights(tmp_path / "k"), weights(tmp_path / "one"))
