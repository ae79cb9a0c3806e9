"""``reproduce``'s stage bookkeeping and profiles (the chain itself runs in the slow suite)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path

import pytest

from neuroflock.core.errors import ConfigError
from neuroflock.workflows import reproduce as reproduce_package
from neuroflock.workflows.evaluate import parse_controllers
from neuroflock.workflows.report.claims import paper_name
from neuroflock.workflows.reproduce import profiles
from neuroflock.workflows.reproduce.orchestrate import (
    _training_times,
    eval_specs,
    planned_stages,
    reproduce,
    seed_ensembles,
    shipped_for,
    sweep_specs,
)
from neuroflock.workflows.reproduce.profiles import (
    CHAIN_RUNS,
    CONFIGS,
    PROFILES,
    eval_config,
    load_profile,
    model_names,
    profile_summary,
)
from neuroflock.workflows.reproduce.stages import WALL_FILE, Stages, run_stage
from neuroflock.workflows.reproduce.work import data_and_models
from neuroflock.workflows.train.config import TrainConfig


def test_stage_skips_same_spec_and_reruns_changed_spec(tmp_path):
    calls = []

    def work(folder):
        calls.append(folder.name)
        (folder / "out.txt").write_text(str(len(calls)))

    stage = tmp_path / "stage"
    assert run_stage(stage, {"a": 1}, work, lambda m: None)
    assert not run_stage(stage, {"a": 1}, work, lambda m: None)
    assert calls == ["stage"]
    assert run_stage(stage, {"a": 2}, work, lambda m: None)
    assert (stage / "out.txt").read_text() == "2"


def test_interrupted_stage_keeps_its_files_for_resume(tmp_path):
    stage = tmp_path / "stage"

    def crash(folder):
        (folder / "partial").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage(stage, {"a": 1}, crash, lambda m: None)
    seen = []
    run_stage(stage, {"a": 1}, lambda f: seen.append((f / "partial").exists()), lambda m: None)
    assert seen == [True]
    # Another spec clears the leftovers before running.
    run_stage(tmp_path / "stage", {"a": 3}, lambda f: seen.append((f / "partial").exists()), print)
    assert seen == [True, False]


def test_stage_differing_only_in_resumable_keys_keeps_its_files(tmp_path):
    stage, seen = tmp_path / "stage", []

    def work(folder):
        seen.append(sorted(p.name for p in folder.iterdir() if not p.name.startswith("stage")))
        (folder / f"round{len(seen)}").write_text("kept")

    run_stage(stage, {"a": 1, "rounds": 2}, work, print, resumable=("rounds",))
    run_stage(stage, {"a": 1, "rounds": 4}, work, print, resumable=("rounds",))
    assert seen == [[], ["round1"]]
    assert not run_stage(stage, {"a": 1, "rounds": 4}, work, print, resumable=("rounds",))
    # Any other key still clears the folder.
    run_stage(stage, {"a": 2, "rounds": 4}, work, print, resumable=("rounds",))
    assert seen[-1] == []


def test_profiles_keep_at_least_ten_runs_and_configs_exist():
    assert set(PROFILES) == {"paper", "quick"}
    for profile in PROFILES.values():
        assert profile.eval_runs >= 10
        for key in profile.evaluations:
            cfg = eval_config(key, profile)
            assert cfg.runs == profile.eval_runs
    assert PROFILES["paper"].data_runs == 100 and PROFILES["paper"].eval_runs == 100
    assert eval_config("collision_n35", PROFILES["paper"]).scenario.agents == 35
    assert eval_config("obstacles_m10", PROFILES["paper"]).scenario.obstacles == 10


def test_quick_extends_paper_and_train_overrides_only_what_differs():
    quick, paper = PROFILES["quick"], PROFILES["paper"]
    # Set in quick.toml ...
    assert (quick.data_runs, quick.train_seeds, quick.lstm_dagger_rounds) == (10, 1, 2)
    assert quick.lstm_scenarios == ("basic", "collision")
    # ... and inherited from paper.toml (or, the sizes, set in both).
    # quick drops the variants (an empty [evaluations] entry) and the sweeps.
    variants = {"collision_n35", "obstacles_m10"}
    assert set(quick.evaluations) == set(paper.evaluations) - variants
    assert len(paper.evaluations) == 6 and variants <= set(paper.evaluations)
    assert all(quick.evaluations[k] == paper.evaluations[k] for k in quick.evaluations)
    assert paper.sizes == (30, 35, 100, 1000) and quick.sizes == ()
    assert quick.filtered_evaluations == ()
    assert [t.split("=")[0] for t in quick.robustness_sweeps] == [
        "delay",
        "delay+predict",
        "wind",
        "wind+observer",
    ]
    assert quick.dnn_dagger_epochs == 10 and paper.dnn_dagger_rounds == 45
    assert quick.lstm_dagger_epochs == 10 and paper.lstm_dagger_epochs == 5
    assert (quick.dagger_runs, paper.dagger_runs) == (6, 10)
    assert (quick.workers, paper.workers) == (1, 2)
    assert paper.seeded_scenarios == ("basic", "collision")
    # [train] changes lr, schedule and (paper) the constant-cost epochs; every other
    # field is TrainConfig's default. quick's [train] merges into paper's key by key.
    cosine = dataclasses.replace(TrainConfig(), lr=1e-3, lr_schedule="cosine")
    assert quick.train == cosine
    assert paper.train == dataclasses.replace(cosine, epoch_steps=2000, val_max=200_000)
    assert TrainConfig().lr == 1e-4 and TrainConfig().epoch_steps == 0


def test_bad_profiles_are_clear_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(profiles, "PROFILE_DIR", tmp_path)
    (tmp_path / "paper.toml").write_text((CONFIGS / "profiles" / "paper.toml").read_text())
    assert load_profile("paper") == PROFILES["paper"]
    (tmp_path / "loop.toml").write_text('extends = "loop"\n')
    with pytest.raises(ConfigError, match="extends itself"):
        load_profile("loop")
    (tmp_path / "short.toml").write_text("eval_runs = 10\n")
    with pytest.raises(ConfigError, match=r"lacks .*animate"):
        load_profile("short")
    (tmp_path / "seeded.toml").write_text('extends = "paper"\n[train]\nseed = 4\n')
    with pytest.raises(ConfigError, match=r"\[train\] may not set seed"):
        load_profile("seeded")
    (tmp_path / "typo.toml").write_text('extends = "paper"\neval_run = 10\n')
    with pytest.raises(ConfigError, match="unknown config key"):
        load_profile("typo")
    with pytest.raises(ConfigError, match=r"unknown profile 'nope'.*known: .*paper"):
        load_profile("nope")
    # Per-scenario tables: TrainConfig fields and teacher config keys, checked on load.
    (tmp_path / "haz.toml").write_text(
        'extends = "paper"\n[scenario_train.obstacles]\nhazard_weight = 10.0\n'
        '[teacher.obstacles]\n"scenario.dmin" = 2.5\n'
    )
    haz = load_profile("haz")
    assert haz.train_for("obstacles").hazard_weight == 10.0
    assert haz.train_for("basic") == haz.train
    # [scenario_budget]: one scenario's rounds differ, the others keep the profile's.
    (tmp_path / "rounds.toml").write_text(
        'extends = "paper"\n[scenario_budget.obstacles]\ndnn_dagger_rounds = 7\n'
    )
    rounds = load_profile("rounds")
    paper = PROFILES["paper"]
    want = (*paper.budget("dnn")[:2], 7, paper.dnn_dagger_epochs)
    assert rounds.budget("dnn", "obstacles") == want
    assert rounds.budget("dnn", "basic") == paper.budget("dnn")
    assert rounds.budget("lstm", "obstacles") == paper.budget("lstm")
    cfg = haz.teacher_config("obstacles", eval_config("obstacles", haz))
    assert cfg.scenario.dmin == 2.5 and eval_config("obstacles", haz).scenario.dmin == 2.0
    for body, match in (
        (
            "[scenario_train.obstacles]\nseed = 2\n",
            r"\[scenario_train.obstacles\] may not set seed",
        ),
        (
            "[scenario_train.obstacles]\nhazard_weight = -1.0\n",
            r"hazard.weight must be in \[0, 1e\+06\], got -1.0",
        ),
        ("[scenario_train]\nobstacles = 3\n", r"\[scenario_train\] holds one table"),
        ('[teacher.obstacles]\n"scenario.dmn" = 2.5\n', "unknown config key 'scenario.dmn'"),
        (
            "[scenario_budget.obstacles]\ndnn_rounds = 3\n",
            r"\[scenario_budget.obstacles\] may not set dnn_rounds \(budget fields: dnn_minutes",
        ),
        ("[scenario_budget.obstacles]\ndnn_dagger_rounds = 2.5\n", "must be a whole number"),
        ("[scenario_budget.obstacles]\ndnn_minutes = -1\n", "must be a number >= 0"),
        ('[scenario_budget.obstacles]\ndnn_epochs = "9"\n', "must be a number >= 0"),
        ('robustness_sweeps = ["gust=1"]\n', "KIND one of noise, delay"),
        ('robustness_evaluation = "nope"\n', "robustness_evaluation names no evaluation"),
        ("robustness_runs = 0\n", "robustness_runs must be at least 1"),
        ('filtered_evaluations = ["nope"]\n', "filtered_evaluations names no evaluation nope"),
        ('shipped_archs = ["gnn"]\n', r"shipped_archs names no architecture gnn \(known: dnn"),
    ):
        (tmp_path / "bad.toml").write_text('extends = "paper"\n' + body)
        with pytest.raises(ConfigError, match=match):
            load_profile("bad")


def test_missing_config_dir_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="missing paper config"):
        eval_config("basic", PROFILES["quick"], tmp_path)


@pytest.mark.slow
def test_micro_chain_writes_every_section(tmp_path):
    micro = dataclasses.replace(
        PROFILES["quick"],
        name="micro",
        data_runs=2,
        data_time=6.0,
        eval_runs=2,
        eval_time=3.0,
        dnn_epochs=2,
        dnn_dagger_rounds=1,
        dnn_dagger_epochs=1,
        lstm_epochs=2,
        lstm_dagger_rounds=2,
        lstm_dagger_epochs=1,
        dagger_runs=2,
        scenarios=("basic",),
        sizes=(6,),
        data3d_runs=2,
        data3d_time=3.0,
        fig5_runs=2,
        fig5_time=3.0,
        chunk_runs=2,
        shipped=False,
        chain_check=False,
    )
    # Two workers: the models and untimed evaluations in spawned processes.
    index = reproduce(micro, tmp_path, only=("basic", "fig5"), log=lambda m: None, workers=2)
    page = index.read_text()
    for text in ("Table I", "Fig. 3", "Fig. 5", "Flock size", "dnc-basic-dnn", "dnc-basic-lstm"):
        assert text in page
    model = json.loads((tmp_path / "models" / "basic-dnn" / "model" / "model.json").read_text())
    assert len(model["dagger"]) == 1
    lstm = json.loads((tmp_path / "models" / "basic-lstm" / "model" / "model.json").read_text())
    assert len(lstm["dagger"]) == 2  # the LSTM's own round count
    # A rerun skips every stage.
    said = []
    reproduce(micro, tmp_path, only=("basic", "fig5"), log=said.append)
    assert all(not m.startswith("skip") or "same config" in m for m in said)
    assert sum(m.startswith("skip") for m in said) >= 7
    wall = json.loads((tmp_path / WALL_FILE).read_text())["invocations"]
    assert [(e["workers"], e["finished"]) for e in wall] == [(2, True), (1, True)]
    assert "of all 2 invocations" in index.read_text()


def test_quick_evaluates_the_shipped_models_and_counts_its_stages():
    quick, paper = PROFILES["quick"], PROFILES["paper"]
    assert quick.shipped and quick.chain_check and not paper.shipped
    assert quick.eval_runs >= 10 and quick.eval_time == paper.eval_time
    scenarios = list(quick.scenarios)
    shipped = shipped_for(quick, scenarios)
    assert shipped_for(paper, scenarios) == {}
    # The paper-style DNNs and LSTMs, then the scenario's recommended model (catalogue)
    # when it is one model; no variant, no ensemble member in a row of its own.
    assert [m.name for m in shipped["basic"]][:3] == ["basic-dnn", "basic-lstm", "basic-set"]
    assert [m.name for m in shipped["collision"]][-1] == "collision-set"
    assert not any(m.name.endswith("-robust") for ms in shipped.values() for m in ms)
    from neuroflock.learning import catalogue

    members = {e.name for e in catalogue.ENTRIES if e.role == "member"}
    assert {"obstacles-set-seed0", "predator-set-seed1"} <= members
    assert not members & {m.name for ms in shipped.values() for m in ms}
    assert [m.name for m in shipped["obstacles"]] == ["obstacles-dnn"]
    # The shipped message models (quick's shipped_archs) fly in their scenario's table
    # after the others, and in no sweep (a message model refuses the delay's prediction).
    assert quick.shipped_archs == ("message",) and paper.shipped_archs == ()
    assert [m.name for m in shipped["predator"]] == ["predator-dnn", "predator-message"]
    assert [m.name for m in shipped["basic"]][3:] == [
        e.name for e in catalogue.ENTRIES if e.name == "basic-message"
    ]
    assert f"dnc:{shipped['predator'][1]}" in eval_specs(quick, "predator", shipped["predator"])
    swept = sweep_specs(quick, shipped["basic"])
    assert swept == [*quick.baselines, *(f"dnc:{m}" for m in shipped["basic"][:3])]
    no_message = dataclasses.replace(quick, shipped_archs=())
    assert [m.name for m in shipped_for(no_message, ["predator"])["predator"]] == ["predator-dnn"]
    # ...the recommended ensemble has one, its members in the catalogue's order.
    ens = [s for s in eval_specs(quick, "obstacles", shipped["obstacles"]) if "+" in s]
    assert [[Path(m).name for m in e[4:].split("+")] for e in ens] == [
        ["obstacles-set-seed0", "obstacles-set-seed1", "obstacles-set-seed2"]
    ]
    ens = [s for s in eval_specs(quick, "predator", shipped["predator"]) if "+" in s]
    assert [Path(m).name for m in ens[0][4:].split("+")] == [
        "predator-set-seed0",
        "predator-set-seed1",
        "predator-set-seed2",
    ]
    keys = list(quick.evaluations)
    n = planned_stages(quick, scenarios, keys, True, shipped, False, True, True)
    unshipped = [s for s in scenarios if s not in shipped]
    models = sum(len(model_names(quick, s)) for s in unshipped)
    fig5 = 1 if "basic3d" in shipped else 3
    # data and models, evaluations, robustness, Fig. 5, the chain's three (no size sweep)
    assert n == len(unshipped) + models + len(keys) + 1 + fig5 + 3
    assert quick.robustness_evaluation == "basic" and quick.robustness_runs >= 1
    # The paper profile trains everything: data and models of every scenario.
    m = planned_stages(paper, scenarios, list(paper.evaluations), True, {}, True, False)
    assert m == len(scenarios) + sum(len(model_names(paper, s)) for s in scenarios) + 10


def test_stage_counter_reports_each_stage(tmp_path):
    said = []
    stages = Stages(2, said.append)
    stages(tmp_path / "a" / "one", {"x": 1}, lambda f: None)
    stages(tmp_path / "a" / "one", {"x": 1}, lambda f: None)
    assert said[0] == "[1/2] a/one" and said[-1].startswith("[2/2] a/one: skipped in")
    assert any(m.startswith("[1/2] a/one: done in") for m in said)


def test_only_takes_known_keys(tmp_path):
    with pytest.raises(ConfigError, match="unknown evaluation"):
        reproduce("quick", tmp_path, only=("basic", "tabel1"))
    with pytest.raises(ConfigError, match="unknown profile"):
        reproduce("fast", tmp_path)
    with pytest.raises(ConfigError, match="train seeds"):
        reproduce("quick", tmp_path, train_seeds=0)


@pytest.mark.slow
def test_wheel_installs_and_reproduces_outside_the_checkout():
    """``scripts/check_wheel.sh``: a non-editable install runs the quick basic chain."""
    script = Path(__file__).resolve().parents[1] / "scripts" / "check_wheel.sh"
    done = subprocess.run(
        ["bash", str(script)], capture_output=True, text=True, timeout=3600, check=False
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "check_wheel: OK" in done.stdout


def test_seed_ensembles_join_each_models_seeds():
    paths = [
        Path("r/models/basic-dnn-s0/model"),
        Path("r/models/basic-dnn-s1/model"),
        Path("r/models/basic-lstm-s0/model"),
        Path("r/models/basic-dnn-s2/model"),
        Path("r/models/obstacles-dnn/model"),
    ]
    dnn = "+".join(str(p) for p in (paths[0], paths[1], paths[3]))
    # One seed of the LSTM, one model of obstacles: no ensemble of either.
    assert seed_ensembles(paths) == [dnn]
    assert seed_ensembles(paths[4:]) == []
    assert parse_controllers(f"dnc:{dnn}")[0].label == (
        "dnc-basic-dnn-s0+basic-dnn-s1+basic-dnn-s2"
    )


def test_a_damaged_stage_marker_is_said_and_the_stage_reruns(tmp_path):
    stage, said = tmp_path / "stage", []
    run_stage(stage, {"a": 1}, lambda f: (f / "out.txt").write_text("1"), said.append)
    (stage / "stage.json").write_text('{"hash": ')
    ran = run_stage(stage, {"a": 1}, lambda f: (f / "again.txt").write_text("2"), said.append)
    assert ran and (stage / "again.txt").exists() and not (stage / "out.txt").exists()
    assert any("stage.json unreadable (JSONDecodeError" in m for m in said)


def test_training_time_note_names_unreadable_files(tmp_path):
    models = tmp_path / "models"
    for name, marker, meta in (
        ("a-dnn", {"seconds": 60.0}, {"provenance": {"training_wall_seconds": 120.0}}),
        ("b-dnn", "{broken", {}),
        ("c-dnn", {"seconds": 30.0}, "{broken"),
    ):
        (models / name / "model").mkdir(parents=True)
        text = marker if isinstance(marker, str) else json.dumps(marker)
        (models / name / "stage.json").write_text(text)
        (models / name / "model" / "model.json").write_text(
            meta if isinstance(meta, str) else json.dumps(meta)
        )
    times, unread = _training_times(models)
    assert times == [("a-dnn", 120.0), ("c-dnn", 30.0)]
    (b, c) = unread
    assert b.startswith("b-dnn: training time unknown") and "stage.json unreadable" in b
    assert c.startswith("c-dnn: the stage's 0.5 min shown") and "model.json unreadable" in c


def test_profile_notes_come_from_the_profile():
    """The header's sentence on a profile is read from it: its own description and
    its numbers (was: constants in report.py, and a docstring's '10 runs')."""
    import re

    quick = PROFILES["quick"]
    assert all(p.description for p in PROFILES.values())
    moved = dataclasses.replace(quick, eval_runs=37, dnn_dagger_rounds=9, description="Hello.")
    text = profile_summary(moved)
    assert text.startswith("Hello.") and "37 runs x 100 time units" in text
    assert "9 DAgger rounds of" in text
    assert f"{quick.eval_runs} runs x" in profile_summary(quick)
    # The module's own account of the quick profile quotes no stale count.
    for n in re.findall(r"(\d+) runs per controller", reproduce_package.__doc__ or ""):
        assert int(n) == quick.eval_runs
    assert "about 10 minutes" not in (reproduce_package.__doc__ or "")


@pytest.mark.slow
def test_quick_chain_check_model_flocks(tmp_path):
    """The chain check's model at the quick profile's budgets flies one component with
    no collision on its runs (2 DAgger rounds of 4 flocks flew D 60.7, 3101 colliding
    states, 4.7 components)."""
    from neuroflock.workflows.evaluate import evaluate

    quick = PROFILES["quick"]
    data_cfg = dataclasses.replace(
        eval_config("basic", quick), runs=quick.data_runs, time=quick.data_time
    )
    (model,), jobs = data_and_models(
        tmp_path, "basic", data_cfg, [("chain-basic-dnn", "dnn", 0)], quick, 1, lambda m: None
    )
    for job in jobs:
        job()
    cfg = dataclasses.replace(eval_config("basic", quick), runs=CHAIN_RUNS)
    evaluate(cfg, parse_controllers(f"dnc:{model}"), tmp_path / "eval")
    (row,) = json.loads((tmp_path / "eval" / "evaluation.json").read_text())["rows"].values()
    assert row["ic_count"] == 0 and row["components_final_mean"] == 1.0
    assert row["final_diameter_mean"] < 35.0


def test_table_iii_evaluations_get_a_filtered_row_per_controller():
    paper, quick = PROFILES["paper"], PROFILES["quick"]
    assert set(paper.filtered_evaluations) == {"obstacles", "predator", "obstacles_m10"}
    assert set(quick.filtered_evaluations) <= set(paper.filtered_evaluations)
    models = [Path("m/obstacles-dnn-s0"), Path("m/obstacles-dnn-s1")]
    specs = eval_specs(paper, "obstacles", models)
    base = ["cmpc", "dmpc", "reynolds", "dnc:m/obstacles-dnn-s0", "dnc:m/obstacles-dnn-s1"]
    assert specs[: len(base)] == base
    filtered = [s for s in specs if s.endswith("@cbf")]
    assert filtered == [f"{s}@cbf" for s in base]  # ensembles are not filtered
    assert not any("@" in s for s in eval_specs(paper, "basic", models))
    # The report keeps a filtered row apart from the paper's rows (no claim made of it).
    assert paper_name("dnc-obstacles-dnn@cbf") == "dnc-obstacles-dnn@cbf"
    assert paper_name("dnc-obstacles-dnn") == "DNC-DNN"
