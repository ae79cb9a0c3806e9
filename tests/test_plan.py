"""``reproduce --plan``: the stage graph, its costs, critical path and schedules."""

from __future__ import annotations

import itertools
import json

import pytest

from neuroflock.commands.cli import main
from neuroflock.core.errors import ConfigError
from neuroflock.workflows.reproduce import orchestrate, profiles
from neuroflock.workflows.reproduce.plan import Plan, PlanStage, build_plan, format_plan


def _planned(name: str, only: tuple[str, ...] = ()) -> int:
    """planned_stages with the arguments reproduce() derives for ``only``."""
    profile = profiles.PROFILES[name]
    keys = [k for k, (_, s) in profile.evaluations.items() if s in profile.scenarios]
    fig5 = True
    if only:
        keys = [k for k in keys if k in only]
        fig5 = "fig5" in only
    scenarios = sorted({profile.evaluations[k][1] for k in keys}, key=profile.scenarios.index)
    shipped = orchestrate.shipped_for(profile, [*scenarios, *(["basic3d"] if fig5 else [])])
    sized = profile.sizes_evaluation in keys and bool(profile.sizes)
    robust = profile.robustness_evaluation in keys and bool(profile.robustness_sweeps)
    chained = profile.chain_check and "basic" in keys
    return orchestrate.planned_stages(
        profile, scenarios, keys, fig5, shipped, sized, chained, robust
    )


@pytest.mark.parametrize(
    ("name", "only"), [("quick", ()), ("quick", ("basic",)), ("paper", ()), ("paper", ("fig5",))]
)
def test_plan_has_the_stages_a_run_makes(name, only):
    plan = build_plan(name, only=only)
    assert len(plan.stages) == _planned(name, only)
    assert len({s.name for s in plan.stages}) == len(plan.stages)


def test_quick_plan_names_the_run_folders():
    names = {s.name for s in build_plan("quick", only=("basic",)).stages}
    assert names == {
        "data/basic",
        "models/chain-basic-dnn",
        "eval/basic",
        "eval/chain",
        "eval/robustness",
    }
    # The size sweep is the paper profile's (quick leaves it out).
    paper = {s.name for s in build_plan("paper", only=("basic",)).stages}
    assert "eval/sizes" in paper


@pytest.mark.parametrize("name", ["quick", "paper"])
def test_order_respects_dependencies_and_path_bounds(name):
    plan = build_plan(name)
    seen: set[str] = set()
    for stage in plan.order():
        assert set(stage.deps) <= seen, stage.name
        seen.add(stage.name)
    assert seen == {s.name for s in plan.stages}
    crit, path = plan.critical_path()
    assert max(s.cost for s in plan.stages) <= crit <= plan.total()
    # The path is a chain of the graph whose costs sum to its length.
    names = plan.by_name()
    assert all(a in names[b].deps for a, b in itertools.pairwise(path))
    assert crit == pytest.approx(sum(names[n].cost for n in path))
    assert plan.schedule(1) == pytest.approx(plan.total())
    for n in (2, 4, 8):
        for phased in (False, True):
            t = plan.schedule(n, phased)
            assert t >= crit - 1e-6 and t >= plan.total() / n - 1e-6
            assert t <= plan.total() + 1e-6


def test_paper_models_dominate_and_every_model_follows_its_data():
    plan = build_plan("paper")
    for s in plan.stages:
        assert s.seconds > 0 and s.memory > 0
        if s.kind == "train":
            assert len(s.deps) == 1 and s.deps[0].startswith("data/")
    _, path = plan.critical_path()
    assert any(n.startswith("models/") and "lstm" in n for n in path)


def test_list_schedule_of_a_small_graph():
    def st(name, seconds, deps=(), phase="train"):
        return PlanStage(name, "train", tuple(deps), seconds, 0, phase)

    plan = Plan("t", [st("a", 1), st("b", 4, ["a"]), st("c", 2, ["a"]), st("d", 3)])
    assert plan.critical_path() == (5.0, ["a", "b"])
    assert plan.total() == 10.0
    assert plan.schedule(2) == pytest.approx(5.0)
    assert plan.schedule(8) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="cycle"):
        Plan("t", [st("a", 1, ["b"]), st("b", 1, ["a"])]).order()
    with pytest.raises(ValueError, match="unknown"):
        Plan("t", [st("a", 1, ["z"])]).order()


def test_measured_seconds_come_from_the_stage_records(tmp_path):
    (tmp_path / "data" / "basic").mkdir(parents=True)
    (tmp_path / "data" / "basic" / "stage.json").write_text(json.dumps({"seconds": 123.0}))
    plan = build_plan("quick", only=("basic",), out=tmp_path)
    data = plan.by_name()["data/basic"]
    assert data.measured == 123.0 and data.cost == 123.0
    assert "measured" in format_plan(plan)


def test_plan_cli_prints_without_out(capsys):
    assert main(["reproduce", "--plan", "--profile", "paper"]) == 0
    out = capsys.readouterr().out
    assert "critical path" in out and "models/basic-lstm-s0" in out
    for n in (1, 2, 4, 8):
        assert any(line.split()[:1] == [str(n)] for line in out.splitlines())


def test_plan_rejects_unknown_evaluations():
    with pytest.raises(ConfigError, match="unknown evaluation"):
        build_plan("quick", only=("tabel1",))
