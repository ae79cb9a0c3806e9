"""Train a model from a :class:`~neuroflock.workflows.train.recipe.Recipe`: its data
(generated from the recipe's data section when absent), the fit, then DAgger.

``neuroflock train`` calls :func:`prepare` (every check before work: the recipe, the
data, the rollouts' flock sizes, the memory and disk) and then :func:`run`; a shipped
model's recipe (``model.json``'s ``recipe``, :func:`model_recipe`) replays the same way.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuroflock.core.budget import RUNTIME_BYTES, Estimate
from neuroflock.core.errors import ConfigError
from neuroflock.learning.catalogue import ensemble_members
from neuroflock.learning.features import feature_size
from neuroflock.learning.modelio import TrainedModel, read_meta, resolve_model
from neuroflock.workflows.dagger import FitInputs, dagger, round_plan
from neuroflock.workflows.dataset.generation import generate
from neuroflock.workflows.dataset.reader import open_dataset
from neuroflock.workflows.train.config import TrainConfig, check_train_config
from neuroflock.workflows.train.fit import FitStart, fit
from neuroflock.workflows.train.recipe import (
    Recipe,
    data_config,
    load_recipe,
    parse_agents,
    recipe_dict,
    recipe_from_dict,
    train_fields,
)

MODEL_BYTES = 16 * 2**20
"""Upper estimate of a model folder without DAgger rounds (weights, checkpoint, JSON)."""


def model_recipe(name: str) -> tuple[Recipe, dict[str, Any] | None]:
    """The recipe of a shipped model, a model folder or a recipe TOML file, and the run
    config its data were generated with (a model's ``data.generate``; None for a file)."""
    if name.endswith(".toml"):
        return load_recipe(name), None
    members = ensemble_members(name) if not Path(name).exists() else ()
    if members:
        raise ConfigError(
            f"{name!r} is an ensemble: replay each member's recipe ({', '.join(members)})"
        )
    folder = resolve_model(name)
    doc = read_meta(folder)
    if not doc.get("recipe"):
        raise ConfigError(f"model {name!r} records no recipe (trained before recipes)")
    generate_cfg = (doc.get("data") or {}).get("generate")
    return recipe_from_dict(doc["recipe"], "recipe"), generate_cfg


def data_path(r: Recipe) -> Path:
    """Where the recipe's data are: ``data.path``, or ``runs/data/SCENARIO``."""
    return Path(r.data.path or f"runs/data/{r.data.scenario}")


def ensure_data(r: Recipe, path: Path, generate_cfg: dict[str, Any] | None, quiet: bool) -> str:
    """Generate the recipe's data into ``path`` unless a complete store is there; returns
    a note comparing the data's fingerprint with the recipe's ('' when they agree)."""
    if not path.exists():
        cfg = data_config(r, generate_cfg)
        if not quiet:
            print(f"generating the recipe's data into {path}", file=sys.stderr, flush=True)
        generate(cfg, path, progress=not quiet)
    got = open_dataset(path).meta.get("fingerprint")
    if r.data.fingerprint and got != r.data.fingerprint:
        return (
            f"note: data {str(path)!r} have fingerprint {str(got)[:16]}..., the recipe's "
            f"{r.data.fingerprint[:16]}... (other data, or a run config that gained fields)"
        )
    return ""


@dataclass
class Plan:
    """A checked training job: the recipe, its data and what it will cost."""

    recipe: Recipe
    cfg: TrainConfig
    ds: Any
    data: Path
    agents: int | tuple[int, ...]
    estimate: Estimate


def estimate(ds: Any, rounds: int, rows: int, size: int = 0) -> Estimate:
    """Memory and disk of training on ``ds``: its features and labels are read whole
    (with a float32 copy of each split); ``rounds`` DAgger rounds write ``rows`` runs of
    the data's n agents in all and keep them for the next fit. ``size``: the feature size
    F trained on when the data are re-encoded (0: the store's)."""
    runs, k, n, f = (int(x) for x in ds.features.shape)  # (R, K, n, F)
    d = int(ds.labels.shape[-1])
    per_run = k * n * ((size or f) + d) * 4
    return Estimate(
        memory=RUNTIME_BYTES + 2 * (runs + rows) * per_run,
        disk=MODEL_BYTES * (1 + rounds) + rows * per_run,
        seconds=0.0,  # bounded by the fit's budget_minutes
        step_seconds=0.0,
        what=f"train on {runs} runs x {k} control steps x {n} agents",
    )


def prepare(r: Recipe, data: Path) -> Plan:
    """Every check before work; ConfigError (one line)."""
    cfg = check_train_config(TrainConfig(**train_fields(r)))
    ds = open_dataset(data)
    if not ds.complete:
        raise ConfigError(f"dataset {str(data)!r} is incomplete: finish it with `generate`")
    if r.dagger.rounds or r.data.encoding or cfg.arch == "set":
        _ = ds.scenario  # DAgger flies the data's scenario, re-encoding needs it
    size = feature_size(ds.scenario, cfg.tokens, "tokens") if cfg.arch == "set" else 0
    agents = parse_agents(r.dagger.agents, r.dagger.rounds)
    n = int(ds.labels.shape[2])
    rows = sum(round_plan(agents, r.dagger.rounds, r.dagger.runs, n)[2])
    return Plan(r, cfg, ds, data, agents, estimate(ds, r.dagger.rounds, rows, size))


def run(plan: Plan, out: str | Path, *, progress: bool, fresh: bool, resume: bool) -> TrainedModel:
    """Fit the plan's model into ``out``, then its DAgger rounds; the recipe and the
    data's identity go into ``model.json``."""
    r, cfg, ds = plan.recipe, plan.cfg, plan.ds
    fingerprint = ds.meta.get("fingerprint") or ""
    recorded = dataclasses.replace(
        r, data=dataclasses.replace(r.data, path=str(plan.data), fingerprint=fingerprint)
    )
    meta = dict(ds.meta, path=str(plan.data), recipe=recipe_dict(recorded))
    features: Any = ds.features
    if cfg.arch == "set":
        features = ds.encode("tokens", neighbors=cfg.tokens, radius=cfg.radius)
        meta.update(encoding="tokens", neighbors=cfg.tokens, radius=cfg.radius)
    elif r.data.encoding and r.data.encoding != ds.encoding:
        features = ds.encode(r.data.encoding)
        meta["encoding"] = r.data.encoding
    model = fit(
        features,
        ds.labels,
        meta,
        cfg,
        out,
        progress=progress,
        start=FitStart(fresh=fresh, require_checkpoint=resume),
    )
    if model.meta["metrics"].get("stopped") == "budget":
        # The epoch it stops at depends on the machine's speed: a replay gives the
        # recorded weights only when each fit stops where the recorded one did.
        print(
            f"note: the fit stopped on its wall-clock budget after "
            f"{model.meta['metrics'].get('epochs')} of {cfg.epochs} epochs; weights then "
            "depend on this machine's speed (--set fit.budget_minutes=N lifts it)",
            file=sys.stderr,
        )
    d = r.dagger
    if d.rounds:
        given = FitInputs(features=features, meta=meta)
        model = dagger(model, ds, cfg, out, d, progress=progress, given=given, fresh=fresh)
    return model
