"""The training settings: :class:`TrainConfig`, its checks and its identity."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from neuroflock.core.config import check_fields
from neuroflock.core.errors import ConfigError
from neuroflock.learning import models
from neuroflock.learning.modelio import ARCHS, PHI_INPUTS, ModelSpec

SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (saved in ``model.json``)."""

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
    """ConfigError (one line) for an out-of-range training config.

    The types are checked as a run config's are (:func:`~neuroflock.core.config.check_fields`):
    every number finite (``lr = inf`` would train nothing and save the initial weights),
    counts integers (not bools, not 2.5); then the ranges, the seed non-negative (numpy
    seeds).
    """
    check_fields(cfg)
    if cfg.arch not in ARCHS:
        known = f"{', '.join(ARCHS[:-1])} or {ARCHS[-1]}"
        raise ConfigError(f"arch must be {known}, got {cfg.arch!r}")
    if not 1 <= cfg.tokens <= 1024:
        raise ConfigError(f"tokens must be an integer in 1..1024, got {cfg.tokens}")
    if not 0 < cfg.radius <= 1e6:
        raise ConfigError(f"radius must be a number in (0, 1e6], got {cfg.radius}")
    if cfg.phi_inputs not in PHI_INPUTS:
        known = ", ".join(PHI_INPUTS)
        raise ConfigError(f"phi inputs must be one of {known}, got {cfg.phi_inputs!r}")
    if cfg.lr_schedule not in SCHEDULES:
        raise ConfigError(f"lr schedule must be one of {', '.join(SCHEDULES)}")
    if cfg.activation and cfg.activation not in ("sigmoid", "relu", "tanh"):
        raise ConfigError(f"activation must be sigmoid, relu or tanh, got {cfg.activation!r}")
    for name in ("batch", "epochs", "patience", "window", "eval_chunk"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if cfg.hazard_weight < 0 or not cfg.hazard_radius > 0:
        raise ConfigError(
            f"hazard weight must be >= 0 and hazard radius > 0, got {cfg.hazard_weight} "
            f"and {cfg.hazard_radius}"
        )
    if cfg.pair_weight < 0 or not cfg.pair_radius > 0:
        raise ConfigError(
            f"pair weight must be >= 0 and pair radius > 0, got {cfg.pair_weight} "
            f"and {cfg.pair_radius}"
        )
    for name in ("epoch_steps", "val_max"):
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{name} must be >= 0, got {getattr(cfg, name)}")
    if cfg.seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {cfg.seed}")
    if min(cfg.hidden, cfg.layers) < 0 or not cfg.lr > 0 or cfg.budget_minutes < 0:
        raise ConfigError("hidden, layers and budget must be >= 0 and lr > 0")
    if not 0 < cfg.val_fraction < 1:
        raise ConfigError(f"val_fraction must be in (0, 1), got {cfg.val_fraction}")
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
