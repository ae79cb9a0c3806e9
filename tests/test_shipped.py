"""The trained models that ship with the package: they load, match their checksums and
provenance, fly, and a shipped name resolves wherever a model folder is taken."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest

from neuroflock.api import simulate
from neuroflock.commands.cli import main
from neuroflock.core.errors import FileFormatError
from neuroflock.learning import catalogue
from neuroflock.learning.modelio import (
    META_FILE,
    WEIGHTS_FILE,
    load_model,
    resolve_model,
    seed_blocks,
    shipped_models,
)
from neuroflock.workflows.reproduce.profiles import paper_config

SHIPPED = shipped_models()
# The paper config each scenario's model is evaluated with (held-out seed 0).
CONFIG = {
    "basic": "table1_basic.toml",
    "collision": "table2_collision.toml",
    "obstacles": "table3_obstacles.toml",
    "predator": "table3_predator.toml",
    "basic3d": "fig5_quadrotor.toml",
}
PROVENANCE = ("command", "git_commit", "training_seeds", "data_seed")
# What names a model's training data: its dataset's fingerprint, or for a message
# model (which flies its own data, no dataset) the checkpoint that holds them.
DATA_IDENTITY = {"message": "checkpoint_sha256"}


def test_the_paper_models_ship():
    """At least the basic and collision DNN and LSTM ship (issue #14)."""
    assert {"basic-dnn", "basic-lstm"} <= set(SHIPPED)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model_loads_and_carries_its_provenance(name):
    folder = SHIPPED[name]
    assert sorted(p.name for p in folder.iterdir()) == sorted([META_FILE, WEIGHTS_FILE])
    model = load_model(folder)  # checks the weights' SHA-256 against model.json
    doc = json.loads((folder / META_FILE).read_text())
    prov, held = doc["provenance"], doc["held_out"]
    assert all(prov.get(k) for k in PROVENANCE), prov
    assert prov.get(DATA_IDENTITY.get(model.spec.arch, "dataset_fingerprint")), prov
    assert prov["shipped_as"] == name and prov["training_wall_seconds"] > 0
    assert name.startswith(model.meta["scenario"]["name"] + "-" + model.spec.arch)
    # Held out: evaluated on seed 0, which its training data never used.
    assert held["seed"] == 0 and held["runs"] >= 20
    assert all(int(b["seed"]) != 0 for b in seed_blocks(doc["data"]["seeds"]))
    assert held["diameter"] > 0 and held["cmpc_diameter"] > 0
    # What ships names no folder of the machine it was trained on.
    recorded = [prov["source_folder"], held["evaluation"], doc["data"].get("path", "")]
    assert not any(p.startswith("/") for p in recorded), recorded
    assert not any(w.startswith("/") for w in prov["command"].split()), prov["command"]


def _is_member(name: str) -> bool:
    return bool(json.loads((SHIPPED[name] / META_FILE).read_text())["provenance"].get("member_of"))


# An ensemble's members (#27: the seeds of a shipped set model) fly as their ensemble
# (the catalogue's entry, one flight of the three); each alone runs with -m slow, which
# keeps the default suite inside its 10 minutes.
ENSEMBLES = sorted(e.name for e in catalogue.ENTRIES if e.is_ensemble)
FLIGHTS = [
    *(pytest.param(n, marks=pytest.mark.slow) if _is_member(n) else n for n in sorted(SHIPPED)),
    *ENSEMBLES,
]


@pytest.mark.parametrize("name", FLIGHTS)
def test_shipped_model_flies(name):
    """4 flocks of the held-out seed, 30 time units, finite throughout: one component
    for the 2D flocking models (basic, collision), no collision for the collision and 3D
    models. (Obstacles and predator split the flock for a while by design, and the 3D
    DNN leaves one flock in 10 split (held out: 1.10 components): their figures are the
    held-out ones of model.json.)"""
    scen = catalogue.entry(name).scenario
    cfg = paper_config(CONFIG[scen])
    cfg = dataclasses.replace(
        cfg, controller="dnc", model=name, runs=4, time=30.0, seed=0, first_run=0
    )
    if scen == "basic3d":
        cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, kind="point"))
    res = simulate(cfg)
    s = res.metrics.summary()
    assert res.nonfinite is None
    if scen in ("basic", "collision"):
        assert s["components_final_mean"] == 1.0, s
    if scen in ("collision", "basic3d"):
        assert s["ic_count"] == 0, s


def test_a_name_resolves_and_a_real_path_wins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_model("basic-dnn") == SHIPPED["basic-dnn"]
    # A folder of the same name in the working directory wins over the shipped model.
    shutil.copytree(SHIPPED["basic-lstm"], tmp_path / "basic-dnn")
    assert resolve_model("basic-dnn") == tmp_path.joinpath("basic-dnn").relative_to(tmp_path)
    assert load_model("basic-dnn").spec.arch == "lstm"
    # A path with a folder part never falls back to a shipped name.
    assert not resolve_model("sub/basic-lstm").exists()


def test_an_unknown_name_lists_the_shipped_models(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileFormatError, match=r"no shipped model has that name.*basic-dnn"):
        load_model("basic-dnm")


def test_cli_takes_a_shipped_name(tmp_path, capsys):
    out = tmp_path / "sim"
    args = ["simulate", "basic", "--controller", "dnc", "--model", "basic-dnn"]
    assert main([*args, "--agents", "8", "--time", "1", "--out", str(out), "--quiet"]) == 0
    assert 'model = "basic-dnn"' in (out / "config.toml").read_text()
    assert main(["models"]) == 0
    listing = capsys.readouterr().out
    assert "basic-dnn" in listing and "18,370" in listing and "vs CMPC" in listing
    assert main(["models", "nope"]) == 2
    assert "no shipped model 'nope'" in capsys.readouterr().err
