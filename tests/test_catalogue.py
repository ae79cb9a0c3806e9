"""The model catalogue: every shipped model is an entry whose name says what it is, one
recommended entry per scenario, ensembles with their members, and the catalogue is what
``neuroflock models`` and ``--controller dnc`` without ``--model`` use."""

from __future__ import annotations

import json

import pytest

from neuroflock.commands.cli import main
from neuroflock.commands.common import check_controller
from neuroflock.controllers.dnc import member_models
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError
from neuroflock.learning import catalogue
from neuroflock.learning.catalogue import Entry, name_problem
from neuroflock.learning.modelio import read_meta, resolve_model, shipped_models

SHIPPED = shipped_models()


def test_every_name_follows_the_convention():
    assert [p for e in catalogue.ENTRIES if (p := name_problem(e))] == []
    # ...and the check can fail: a date, a seed suffix of the old form, a wrong scenario.
    bad = [
        Entry("basic-set-2026", "basic", "set", ""),
        Entry("obstacles-set-s0", "obstacles", "member", ""),
        Entry("obstacles-set-seed7", "obstacles", "member", ""),
        Entry("collision-set", "basic", "set", ""),
    ]
    assert all(name_problem(e) for e in bad)


def test_the_catalogue_is_what_ships():
    singles = {e.name for e in catalogue.ENTRIES if not e.is_ensemble}
    assert singles == set(SHIPPED)
    assert "basic-set-pv" not in SHIPPED  # superseded: its recipe is in studies/recipes


@pytest.mark.parametrize("scenario", catalogue.SCENARIOS)
def test_one_recommended_and_one_paper_model_per_scenario(scenario):
    rec = catalogue.entry(catalogue.recommended(scenario))
    assert rec is not None and rec.scenario == scenario and rec.role != "member"
    for name in rec.members or (rec.name,):
        assert read_meta(SHIPPED[name])["scenario"]["name"] == scenario
    paper = catalogue.entry(catalogue.PAPER[scenario])
    assert paper is not None and paper.role == "paper" and paper.name in SHIPPED


def test_ensemble_members_are_their_training_seeds():
    ensembles = [e for e in catalogue.ENTRIES if e.is_ensemble]
    assert {e.name for e in ensembles} == {"obstacles-set", "predator-set"}
    for e in ensembles:
        for name in e.members:
            doc = read_meta(SHIPPED[name])
            seed = int(catalogue.MEMBER.match(name)["seed"])
            assert doc["recipe"]["fit"]["seed"] == seed, name
            assert doc["provenance"]["member_of"] == e.name
            assert doc["provenance"]["shipped_as"] == name
        assert member_models(e.name) == list(e.members)


def test_retired_names_resolve_to_the_renamed_models():
    for old, new in catalogue.ALIASES.items():
        assert resolve_model(old) == SHIPPED[new]
    assert member_models("basic-set") == ["basic-set"]
    with pytest.raises(ConfigError, match="no recommended model for scenario 'nowhere'"):
        catalogue.recommended("nowhere")


def test_models_marks_the_recommended_and_lists_ensembles(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    starred = [line.split()[1] for line in out.splitlines() if line.startswith("* ")]
    assert sorted(starred) == sorted(catalogue.RECOMMENDED.values())
    line = next(t for t in out.splitlines() if t.split()[1:2] == ["obstacles-set"])
    assert "members: obstacles-set-seed0, obstacles-set-seed1, obstacles-set-seed2" in line
    assert main(["models", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows if r["recommended"]] == list(
        dict.fromkeys(e.name for e in catalogue.ENTRIES if e.name in starred)
    )


def test_dnc_without_a_model_flies_the_recommended_one(capsys):
    cfg = RunConfig(scenario=ScenarioConfig(name="collision", agents=30), controller="dnc")
    got = check_controller(cfg)
    assert got.model == "collision-set"
    err = capsys.readouterr().err
    assert "recommended model collision-set" in err and err.count("\n") == 1


def _shipped_table():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "shipped_table.py"
    spec = importlib.util.spec_from_file_location("shipped_table", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_models_tables_are_the_catalogues():
    """scripts/shipped_table.py: one row per entry, the recommended in bold; a page with
    its markers gets the table between them (README.md: what main's test_docs checks)."""
    mod = _shipped_table()
    rows = mod.table()[2:]
    assert len(rows) == len(catalogue.ENTRIES)
    assert sum("(recommended)" in r for r in rows) == len(catalogue.RECOMMENDED)
    page = f"intro\n{mod.START}\nold table\n{mod.END}\nafter\n"
    filled = mod.readme_with_table(page)
    assert filled.startswith("intro\n") and filled.endswith("after\n")
    assert "old table" not in filled and mod.readme_with_table(filled) == filled
    assert "| **`obstacles-set`** (recommended) | obstacles | set |" in filled
    with pytest.raises(SystemExit):
        mod.readme_with_table("no markers")


def test_an_ensemble_replays_member_by_member():
    from neuroflock.workflows.train.replay import model_recipe

    with pytest.raises(ConfigError, match="'predator-set' is an ensemble: replay each member"):
        model_recipe("predator-set")
    recipe, _ = model_recipe("predator-set-seed1")
    assert recipe.fit.seed == 1


def test_message_models_are_catalogued_variants_that_replay():
    """The shipped message-passing models (#41): named SCENARIO-message, variants (on the
    held-out runs none is better than its scenario's recommended entry: basic's flies
    at the set model's distance from CMPC's D, the predator's lets the predator in,
    docs/results.md), and their recipe replays with ``neuroflock train --recipe NAME``
    (the message trainer's job)."""
    from neuroflock.workflows.train.message import message_job
    from neuroflock.workflows.train.recipe import check_recipe
    from neuroflock.workflows.train.replay import model_recipe

    messages = [e for e in catalogue.ENTRIES if catalogue.NAME.match(e.name)[2] == "message"]
    assert {"basic-message", "predator-message"} <= {e.name for e in messages}
    assert not name_problem(Entry("predator-message", "predator", "variant", ""))
    assert name_problem(Entry("predator-messages", "predator", "variant", ""))
    for e in messages:
        doc = read_meta(SHIPPED[e.name])
        assert e.role == "variant" and catalogue.RECOMMENDED[e.scenario] != e.name
        assert doc["architecture"]["arch"] == "message" and doc["scenario"]["name"] == e.scenario
        held = doc["held_out"]
        assert 0 <= held["one_piece"] <= 1 and 0 <= held["cmpc_one_piece"] <= 1
        recipe, generate = model_recipe(e.name)
        job = message_job(check_recipe(recipe), generate)
        assert job.ctrl.spec.rounds == doc["architecture"]["rounds"]
        assert job.cfg.scenario.name == e.scenario
    recipe = model_recipe("predator-message")[0]
    assert recipe.data.set == ("scenario.dpred_min=6", "scenario.dmin=3")
    # The predator's model carries a message state trained through 16-step windows.
    assert recipe.arch.carry and recipe.arch.window == 16
    assert message_job(check_recipe(recipe), None).window == 16
