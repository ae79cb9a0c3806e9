"""The training recipe (issue #44): one typed config for everything that makes a model,
stored whole in every shipped model.json and replayed by ``train --recipe``; and one
validation mechanism for run configs, recipes and model files."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import neuroflock.commands.learn as learn
from neuroflock.commands.cli import main, make_parser
from neuroflock.core.config import RunConfig, from_dict, validate
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.fields import dumps_toml
from neuroflock.learning.modelio import META_FILE, load_model, read_meta, shipped_models
from neuroflock.workflows.train.recipe import (
    MESSAGE_ONLY,
    Recipe,
    check_recipe,
    load_recipe,
    recipe_from_dict,
)

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = shipped_models()


def _missing(data: dict, cls: type, where: str = "") -> list[str]:
    """Every field of ``cls`` (recursively) that ``data`` does not name."""
    out = []
    for f in dataclasses.fields(cls):
        if f.name not in data:
            out.append(where + f.name)
        elif dataclasses.is_dataclass(getattr(cls(), f.name)):
            out += _missing(data[f.name], type(getattr(cls(), f.name)), f"{where}{f.name}.")
    return out


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_every_shipped_recipe_parses_and_names_every_field(name):
    doc = read_meta(SHIPPED[name])
    # No default fills a gap (the message arch's own fields are not another arch's).
    message = doc["architecture"]["arch"] == "message"
    assert sorted(_missing(doc["recipe"], Recipe)) == ([] if message else sorted(MESSAGE_ONLY))
    recipe = recipe_from_dict(doc["recipe"])
    assert from_dict(RunConfig, doc["data"]["generate"]).scenario.name == recipe.data.scenario
    if message:  # trained by state on the flocks it flew: no dataset, no epochs
        arch = doc["architecture"]
        for key in ("tokens", "rounds", "width", "carry", "phi_inputs"):
            assert getattr(recipe.arch, key) == arch[key], key
        assert recipe.dagger.rounds == doc["data"]["dagger_rounds"]
        assert doc["data"]["runs"] == recipe.data.runs + recipe.dagger.rounds * recipe.dagger.runs
        return
    # Its fit is the model's last fit (DAgger retrains with the DAgger epochs).
    training = {k: v for k, v in doc["training"].items() if k != "parameters"}
    for key in ("arch", "hidden", "layers", "activation", "lr", "lr_schedule", "batch", "seed"):
        section = "arch" if key in ("arch", "hidden", "layers", "activation") else "fit"
        assert getattr(getattr(recipe, section), key) == training[key]
    assert recipe.dagger.rounds == len(doc.get("dagger") or [])
    assert doc["data"]["fingerprint"] == doc["provenance"]["dataset_fingerprint"]


def test_basic_set_pv_recipe_names_the_view_its_command_left_out():
    """Its command had no --tokens/--radius/--phi-inputs: the recipe takes them from
    the model's architecture (K 16 within 10, pv), not from today's defaults."""
    arch = load_recipe(ROOT / "studies" / "recipes" / "basic-set-pv.toml").arch
    assert (arch.tokens, arch.radius, arch.phi_inputs) == (16, 10.0, "pv")


FORM = re.compile(
    r"^(?:'[^']*': )?(?:(?P<path>[a-z_.]+) (?:expects an integer, got 'x'|must be "
    r"(?:in [\[(][^,]+, [^\])]+[\])]|[<>]=? \S+), got -1)"
    r"|unknown config key '(?P<key>[a-z_.]+)' \(known: [a-z0-9_, ]+\))$"
)


def _model_error(tmp_path: Path, section: str, key: str, value) -> str:
    src = SHIPPED["basic-dnn"]
    dst = tmp_path / f"{key}-{value}"
    shutil.copytree(src, dst)
    doc = json.loads((dst / META_FILE).read_text())
    doc[section][key] = value
    (dst / META_FILE).write_text(json.dumps(doc))
    with pytest.raises(FileFormatError) as info:
        load_model(dst)
    return str(info.value)


def _config_error(fn) -> str:
    with pytest.raises(ConfigError) as info:
        fn()
    return str(info.value)


@pytest.mark.parametrize("value", ["x", -1, "nope"])
def test_one_message_form_for_run_configs_recipes_and_model_files(tmp_path, value):
    """The same bad value, as a wrong type ('x' for a count), out of range (-1) or an
    unknown key, gives one message form wherever it is: a run config, a recipe, a
    model file (which adds only the file's name in front)."""
    if value == "nope":
        run = _config_error(lambda: from_dict(RunConfig, {"scenario": {"nope": 1}}))
        rec = _config_error(lambda: recipe_from_dict({"fit": {"nope": 1}}))
        mod = _model_error(tmp_path, "architecture", "nope", 1)
        wants = ("scenario.nope", "fit.nope", "architecture.nope")
        group = "key"
    else:
        run = _config_error(lambda: validate(from_dict(RunConfig, {"perturb": {"delay": value}})))
        rec = _config_error(lambda: recipe_from_dict({"fit": {"batch": value}}))
        mod = _model_error(tmp_path, "architecture", "hidden", value)
        wants = ("perturb.delay", "fit.batch", "architecture.hidden")
        group = "path"
    for msg, want in zip((run, rec, mod), wants, strict=True):
        m = FORM.match(msg)
        assert m is not None and m.group(group) == want, msg
        assert "\n" not in msg
    assert mod.startswith(f"'{tmp_path}") and not run.startswith("'")


def test_recipe_round_trips_through_toml_and_set(tmp_path):
    r = recipe_from_dict(read_meta(SHIPPED["basic-set"])["recipe"])
    (tmp_path / "r.toml").write_text(dumps_toml(r))
    assert load_recipe(tmp_path / "r.toml") == r
    with pytest.raises(ConfigError, match=r"dagger\.agents sizes the DAgger rollouts"):
        check_recipe(
            dataclasses.replace(r, dagger=dataclasses.replace(r.dagger, rounds=0, agents="60"))
        )


def test_train_flags_and_help_are_generated_from_the_recipe():
    """Every recipe field has a flag whose help gives its default (no hand-written
    default in learn.py: the recipe is the one source)."""
    train = make_parser()._subparsers._group_actions[0].choices["train"]
    helps = {a.dest: a.help for a in train._actions}
    for section in ("arch", "fit", "hazard", "dagger"):
        part = getattr(Recipe(), section)
        for f in dataclasses.fields(part):
            text = helps[f"{section}.{f.name}"]
            assert "default " in text and len(text) > 30, (section, f.name, text)
    assert "(default 1e-4" not in Path(learn.__file__).read_text()
    assert re.search(r"default \d", Path(learn.__file__).read_text()) is None
    assert "(default 0.0001)" in helps["fit.lr"] or "default 0.0001" in helps["fit.lr"]


TINY_RECIPE = """
[data]
scenario = "basic"
config = "table1_basic.toml"
set = ["scenario.agents=6"]
runs = 4
time = 3.0
seed = 1
path = "{path}"

[arch]
arch = "dnn"
hidden = 8
layers = 1

[fit]
lr = 1e-3
epochs = 2
batch = 32

[dagger]
rounds = 1
runs = 1
epochs = 1
"""


@pytest.mark.slow
def test_a_short_recipe_trained_twice_gives_bit_identical_weights(tmp_path, capsys):
    """train --recipe FILE generates the data it names where they are absent, and the
    same recipe trained twice gives the same bytes."""
    recipe = tmp_path / "tiny.toml"
    recipe.write_text(TINY_RECIPE.format(path=tmp_path / "data"))
    for out in ("a", "b"):
        argv = ["train", "--recipe", str(recipe), "--out", str(tmp_path / out), "--quiet"]
        assert main(argv) == 0, capsys.readouterr().err
    assert (tmp_path / "data").is_dir()
    a, b = load_model(tmp_path / "a"), load_model(tmp_path / "b")
    for name in a.tensors:
        np.testing.assert_array_equal(a.tensors[name], b.tensors[name])
    stored = recipe_from_dict(read_meta(tmp_path / "a")["recipe"])
    assert stored.data.fingerprint and stored.dagger.rounds == 1
    # Replayed from the model it made: the same weights again.
    argv = ["train", "--recipe", str(tmp_path / "a"), "--out", str(tmp_path / "c"), "--quiet"]
    assert main(argv) == 0
    c = load_model(tmp_path / "c")
    for name in a.tensors:
        np.testing.assert_array_equal(a.tensors[name], c.tensors[name])
