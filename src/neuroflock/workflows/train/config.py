"""The training settings: :class:`TrainConfig`, its checks and its identity."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from neuroflock.core.fields import check_fields
from neuroflock.learning import models
from neuroflock.learning.modelio import ModelSpec
from neuroflock.workflows.train.recipe import SCHEDULES, recipe_of_training

__all__ = ["SCHEDULES", "TrainConfig", "check_train_config"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides one fit (saved in ``model.json`` as ``training``): the
    recipe's arch, fit and hazard sections, flat
    (:func:`~neuroflock.workflows.train.recipe.train_fields`); each field's help, range
    and unit are the recipe's (:class:`~neuroflock.workflows.train.recipe.Recipe`)."""

    arch: str = "dnn"
    """``dnn``, ``lstm`` (the paper's) or ``set`` (neighbourhood tokens, issue #27)."""
    hidden: int = 0
    """Units per hidden layer; 0: the paper's (DNN 64, 3D DNN 84, LSTM 34)."""
    layers: int = 0
    """Hidden layers; 0: the paper's (DNN 5, LSTM 2)."""
    activation: str = ""
    """Hidden (DNN) or cell (LSTM) activation; empty: the paper's (sigmoid; 3D DNN relu)."""
    window: int = 16
    """LSTM training window W in control steps."""
    lr: float = 1e-4
    """Adam learning rate (the paper's 1e-4)."""
    lr_schedule: str = "constant"
    """``constant`` (the paper's) or ``cosine`` (decay over ``epochs`` to 1% of ``lr``)."""
    b1: float = 0.9
    """Adam's first-moment decay (the paper's 0.9)."""
    b2: float = 0.999
    """Adam's second-moment decay (the paper's 0.999)."""
    eps: float = 1e-8
    """Adam's epsilon (the paper's 1e-8)."""
    batch: int = 500
    """Minibatch size in (state, action) samples (the paper's 500); the LSTM's minibatch
    is ``batch // window`` windows (500 // 16 = 31), the same samples per step."""
    epochs: int = 10_000
    """Epoch budget (the paper's 10,000)."""
    budget_minutes: float = 0.0
    """Wall-clock budget; 0: 15 minutes for the DNN, 30 for the LSTM."""
    patience: int = 100
    """Stop after this many epochs without a better validation loss."""
    val_fraction: float = 0.2
    """Fraction of the runs held out for validation (at least one run)."""
    seed: int = 0
    """Seed of the split, the initial weights and the shuffles."""
    std_floor: float = 1e-3
    """Floor under every normaliser std."""
    eval_chunk: int = 8192
    """Samples (windows) per chunk when evaluating the validation loss."""
    epoch_steps: int = 0
    """Optimiser steps per epoch, their minibatches drawn uniformly (with replacement)
    from the whole training set; 0: one pass over the training set. Set, an epoch costs
    the same however much data DAgger has gathered."""
    val_max: int = 0
    """At most this many validation samples (a seeded subset; LSTM: ``val_max // window``
    windows); 0: all of them. Bounds the cost of each epoch's validation pass."""
    hazard_weight: float = 0.0
    """Extra loss weight of samples nearer than ``hazard_radius`` to a hazard of the
    scenario (an obstacle, the predator: ``features.hazard_distance``): such a sample
    counts ``1 + hazard_weight`` times. 0: every sample counts once (the paper's)."""
    hazard_radius: float = 4.0
    """Distance to a hazard [length] under which ``hazard_weight`` applies."""
    pair_weight: float = 0.0
    """Extra loss weight of samples whose nearest neighbour is nearer than
    ``pair_radius`` (``features.neighbour_distance``): the states a collision comes
    from. Added to ``hazard_weight`` where both apply. 0: off."""
    pair_radius: float = 3.0
    """Distance to the nearest neighbour [length] under which ``pair_weight`` applies."""
    tokens: int = 24
    """``set``: the most neighbour tokens K an agent sees (the data are re-encoded).
    24 within radius 20: a wider view flew 4.2% -> 0.4% over CMPC (docs/learning.md
    section 4); the first set models used 16 within 10."""
    radius: float = 20.0
    """``set``: sensing radius [length]; the 5 nearest are in view beyond it."""
    phi_inputs: str = "geo"
    """``set``: what phi sees of a token, ``geo`` or ``pv`` (the first set models;
    ``modelio.PHI_INPUTS``); unused by the DNN and LSTM."""

    def budget_seconds(self) -> float:
        minutes = self.budget_minutes or (30.0 if self.arch == "lstm" else 15.0)
        return 60.0 * minutes

    def spec(self, inputs: int, outputs: int, hazards: int = 0) -> ModelSpec:
        """The architecture for ``inputs`` features and ``outputs`` values; ``hazards``:
        the set layout's world tokens (``tokens.hazard_tokens`` of the scenario)."""
        if self.arch == "set":
            return models.paper_spec(
                "set",
                inputs,
                outputs,
                hidden=self.hidden or None,
                layers=self.layers or None,
                activation=self.activation or None,
                tokens=self.tokens,
                phi_inputs=self.phi_inputs,
                hazard_tokens=hazards,
            )
        return models.paper_spec(
            self.arch,
            inputs,
            outputs,
            hidden=self.hidden or None,
            layers=self.layers or None,
            activation=self.activation or None,
            window=self.window,
        )


def check_train_config(cfg: TrainConfig) -> TrainConfig:
    """ConfigError (one line) for a bad training config: it is checked as the recipe
    sections it comes from (:func:`~neuroflock.workflows.train.recipe.recipe_of_training`:
    types, ranges and allowed values of the fields, one mechanism for every setting)."""
    check_fields(cfg)
    recipe_of_training(dataclasses.asdict(cfg))
    return cfg


LATER_FIELDS = {
    "hazard_weight": ("hazard_weight", "hazard_radius"),
    "pair_weight": ("pair_weight", "pair_radius"),
}
"""TrainConfig fields added after models were trained, by the weight that switches them
on: left out of a config's identity while it is 0, so those models' checkpoints, DAgger
rounds and ``reproduce`` stages still resume."""
SET_FIELDS = ("tokens", "radius", "phi_inputs")
"""TrainConfig fields of the set arch only: left out of the DNN's and LSTM's identity."""


def config_identity(cfg: TrainConfig) -> dict[str, Any]:
    """The fields of ``cfg`` that name a training run (hashed by resumable jobs)."""
    fields = dataclasses.asdict(cfg)
    for switch, names in LATER_FIELDS.items():
        if not getattr(cfg, switch):
            for k in names:
                fields.pop(k)
    if cfg.arch != "set":
        for k in SET_FIELDS:
            fields.pop(k)
    elif cfg.phi_inputs == "pv":
        fields.pop("phi_inputs")  # the set models trained before it still resume
    return fields


SESSION_FIELDS = ("budget_minutes", "patience", "eval_chunk")
"""TrainConfig fields that may change between invocations of one resumable job."""
