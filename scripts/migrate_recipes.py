"""Write the whole training recipe into every shipped model.json (weights untouched).

A shipped model recorded how it was made as a command string plus the ``training``
section (the flat fit config of its last fit). This script turns both into a
:class:`~neuroflock.workflows.train.recipe.Recipe` that names every field:

- arch, fit and hazard: the ``training`` section; where it lacks a field (models trained
  before the field existed) the value that field's absence meant then, named below
  (``GAPS``), never a silent default; ``phi_inputs`` from the ``architecture``;
- fit.epochs: the first fit's epoch budget (``--epochs`` of the command; ``training``
  holds the last retraining's, which is the DAgger epochs);
- dagger: rounds and runs per round from the recorded rounds (``dagger``), the retraining
  epochs from ``training.epochs``, perturbations from ``dagger_perturb``;
- data: the scenario's paper config with the teacher overrides its data path names,
  the base runs (the first DAgger run's index), time and seed; the recorded
  fingerprint. The data's run config goes to ``data.generate``.

Models trained by the paper profile (``studies/paper_models.py``) record no flags: their
first-fit epochs are the paper profile's (``PAPER_FIRST_EPOCHS``).

    python scripts/migrate_recipes.py [--check]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shlex
import sys
from pathlib import Path

from neuroflock.core.fields import to_dict
from neuroflock.core.io import write_json
from neuroflock.learning.modelio import META_FILE, read_meta
from neuroflock.workflows.train.recipe import (
    DaggerRecipe,
    DataRecipe,
    Recipe,
    check_recipe,
    data_config,
    recipe_dict,
    recipe_of_training,
)

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "neuroflock" / "learning" / "shipped"
CONFIG = {
    "basic": "table1_basic.toml",
    "collision": "table2_collision.toml",
    "obstacles": "table3_obstacles.toml",
    "predator": "table3_predator.toml",
    "basic3d": "fig5_quadrotor.toml",
}
"""The paper config each scenario's training data were generated with (docs/results.md)."""
TEACHER = {
    "obstacles-m30": ("scenario.dmin=3.0",),
    "predator-m6d30": ("scenario.dpred_min=6", "scenario.dmin=3.0"),
}
"""Teacher overrides by data folder name (its ``m30``/``m6d30`` suffixes)."""
GAPS = {
    "hazard_weight": 0.0,  # no hazard weighting existed: every sample counted once
    "hazard_radius": 4.0,  # unused at weight 0
    "pair_weight": 0.0,  # no pair weighting existed
    "pair_radius": 3.0,  # unused at weight 0
    "tokens": 24,  # dnn/lstm: unused (set-only field)
    "radius": 20.0,  # dnn/lstm: unused (set-only field)
}
"""Training fields absent from older ``training`` sections, by what their absence meant."""
PAPER_FIRST_EPOCHS = {"dnn": 30, "lstm": 15}
"""The paper profile's first-fit epochs (``dnn_epochs``, ``lstm_epochs``)."""


def command_flag(command: str, flag: str) -> str | None:
    """The value of ``flag`` in a recorded command line (None if absent)."""
    words = shlex.split(command.split("#")[0])
    return words[words.index(flag) + 1] if flag in words else None


def recipe_of(doc: dict) -> Recipe:
    """The full recipe of a shipped model's ``model.json`` ``doc``."""
    training = {k: v for k, v in doc["training"].items() if k != "parameters"}
    arch = doc["architecture"]
    for key, value in GAPS.items():
        training.setdefault(key, value)
    training.setdefault("phi_inputs", arch.get("phi_inputs", "pv"))
    command = (doc.get("provenance") or {}).get("command", "")
    rounds = doc.get("dagger") or []
    retrain_epochs = int(training["epochs"]) if rounds else 0
    first = command_flag(command, "--epochs")
    training["epochs"] = int(first) if first else PAPER_FIRST_EPOCHS[arch["arch"]]
    perturb = dict(doc.get("dagger_perturb") or {})
    every = int(perturb.pop("every", 1))
    dagger = DaggerRecipe(
        rounds=len(rounds),
        runs=rounds[0]["new_runs"][1] - rounds[0]["new_runs"][0] + 1 if rounds else 10,
        agents="",
        epochs=retrain_epochs,
        perturb_every=every,
        perturb=dataclasses.replace(DaggerRecipe().perturb, **perturb),
    )
    data = doc["data"]
    scenario = doc["scenario"]["name"]
    folder = Path(data.get("path") or f"data/{scenario}").name
    seeds = data["seeds"] if isinstance(data["seeds"], dict) else data["seeds"][0]
    base_runs = rounds[0]["new_runs"][0] if rounds else len(seeds["runs"])
    plant = doc["plant"]
    control_dt = plant["eta"] * plant["dt"]
    base = Recipe(
        data=DataRecipe(
            scenario=scenario,
            config=CONFIG[scenario],
            set=TEACHER.get(folder, ()),
            runs=base_runs,
            time=100.0,
            seed=int(seeds["seed"]),
            path=f"runs/data/{folder}",
            fingerprint=(doc.get("provenance") or {}).get("dataset_fingerprint") or "",
            encoding="",
        ),
        dagger=dagger,
    )
    # The run time: the config's whole time units that give the recorded control steps.
    steps = int(data["control_steps"])
    time = next(
        t
        for t in (100.0, 120.0, steps * control_dt)
        if math.ceil(round(t / control_dt, 9)) == steps
    )
    base = dataclasses.replace(base, data=dataclasses.replace(base.data, time=time))
    return check_recipe(recipe_of_training(training, base))


def missing_fields(recipe: dict, cls: type = Recipe, where: str = "") -> list[str]:
    """Dotted names of every field of ``cls`` the stored ``recipe`` dict lacks."""
    out = []
    for f in dataclasses.fields(cls):
        path = f"{where}{f.name}"
        if f.name not in recipe:
            out.append(path)
        elif dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None):
            out += missing_fields(recipe[f.name], f.type, path + ".")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="change nothing: print the recipes")
    args = ap.parse_args()
    for folder in sorted(p for p in SHIPPED.iterdir() if (p / META_FILE).is_file()):
        doc = read_meta(folder)
        if "recipe" in doc:
            # Migrated already: its command now replays the recipe, and the first fit's
            # epochs it was read from are gone (recomputing would guess them).
            print(f"{folder.name}: holds its recipe already, left as it is")
            continue
        recipe = recipe_of(doc)
        print(
            f"{folder.name}: {recipe.arch.arch}, {recipe.dagger.rounds} DAgger rounds, "
            f"data {recipe.data.path} ({recipe.data.runs} runs, seed {recipe.data.seed})"
        )
        if args.check:
            continue
        doc["recipe"] = recipe_dict(recipe)
        doc["data"]["fingerprint"] = recipe.data.fingerprint
        doc["data"]["generate"] = to_dict(data_config(recipe))
        prov = doc.setdefault("provenance", {})
        if not prov.get("command", "").startswith("neuroflock train --recipe"):
            prov["recorded_command"] = prov.get("command", "")
        prov["command"] = f"neuroflock train --recipe {folder.name}"
        write_json(folder / META_FILE, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
