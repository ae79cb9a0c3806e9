"""The distributed neural controller (DNC): one learned network shared by every agent.

Every agent of every flock applies the same network to its own local features
(:func:`neuroflock.learning.features.encode`: its own state and its N nearest
neighbours', plus obstacle points, target or predator where the scenario has them).
The network's dense layers act on the last axis, so one call over ``(B, n, F)`` is
the per-agent network vmapped over agents and flocks. Per control step:

.. math::
    a_i = \\mathrm{bound}_{\\bar a}\\big(\\sigma_y \\odot f_\\theta((x_i - \\mu_x) / \\sigma_x)
          + \\mu_y\\big)

with the normalisers fitted on the training data. The LSTM variant carries its
``(h, c)``, each ``(B, n, layers, hidden)``, from one control step to the next, from
zeros at the start (as its training windows start).

The controller object holds only static configuration (it is hashable, a jit static
argument); the network weights and normalisers are its ``params`` pytree, built from
the model folder ``cfg.model`` by the registered factory.

An ensemble (``cfg.model = "A+B+C"``, e.g. one model per training seed) runs every
member on the same features and applies the mean of their accelerations (bounded once,
after the mean); the members must share architecture, features and scenario. Its
params are the members' pytrees stacked on a leading axis, an LSTM's carry gains that
axis too.

A model folder of arch ``message`` (the message-passing model of issue #41) is flown by
the same factory as :class:`~neuroflock.controllers.message.MessageDNC`, alone.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from neuroflock.controllers.base import register_controller
from neuroflock.controllers.message import MessageDNC, message_model
from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState, bound_norm
from neuroflock.learning import models
from neuroflock.learning.catalogue import ensemble_members
from neuroflock.learning.features import encode, feature_size
from neuroflock.learning.modelio import MESSAGE_ARCH, ModelSpec, TrainedModel, load_model
from neuroflock.learning.models import from_tensors
from neuroflock.learning.tokens import hazard_tokens
from neuroflock.scenarios import Scenario


@dataclass(frozen=True)
class DNC:
    """A learned distributed controller; ``params`` come from :func:`dnc_params`."""

    spec: ModelSpec
    scenario: Scenario
    encoding: str
    neighbors: int
    amax: float
    name: str = "dnc"
    members: int = 1
    """Models averaged (1: one model; more: params stacked on a leading axis)."""
    radius: float = 0.0
    """Sensing radius of a ``set`` model's tokens (unused by the slot encodings)."""
    rows: int = 0
    """Command only each flock's first ``rows`` agents (0: all). A local view of the
    perturbation model (``controllers/perturb.py``) is a flock whose row 0 is the
    observer and only its command is used: the others' features (their kNN within the
    view) and networks need not be computed."""

    def init(self, params: dict[str, Any], state: FlockState) -> tuple:
        if self.spec.arch != "lstm":
            return ()
        agents = min(self.rows, state.agents) if self.rows else state.agents
        shape = (state.batch, agents, self.spec.layers, self.spec.hidden)
        if self.members > 1:
            shape = (self.members, *shape)
        return (jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.float32))

    @property
    def knn_slots(self) -> int:
        """kNN slots its features read (0: none, the ``tokens`` encoding); a wrapper that
        has the flock's kNN passes it to :meth:`step` (``idx``) instead of a second one."""
        return 0 if self.encoding == "tokens" else self.neighbors

    def features(self, state: FlockState, idx: Array | None = None) -> Array:
        """Raw (unnormalised) features ``(B, n, F)`` (``(B, rows, F)`` with :attr:`rows`);
        ``idx``: see :meth:`step`."""
        return encode(
            state, self.scenario, self.encoding, self.neighbors, self.radius, idx, self.rows
        )

    def step(
        self, params: dict[str, Any], state: FlockState, carry: tuple, idx: Array | None = None
    ) -> tuple[Array, tuple]:
        """Accelerations ``(B, n, d)`` (``(B, rows, d)`` with :attr:`rows`) and the carry;
        ``idx (B, n, K)``, ``K >=`` :attr:`knn_slots`: the flock's kNN if the caller
        has it (the same slots)."""
        feats = self.features(state, idx)
        if self.members == 1:
            acc, carry = self._network(params, feats, carry)
        else:
            acc, carry = jax.vmap(self._network, in_axes=(0, None, 0))(params, feats, carry)
            acc = jnp.mean(acc, axis=0)
        return bound_norm(acc, self.amax), carry

    def _network(self, params: dict[str, Any], feats: Array, carry: tuple) -> tuple:
        """One model's unbounded accelerations ``(B, n, d)`` from raw features."""
        x = (feats - params["x_mean"]) / params["x_std"]
        if self.spec.arch != "lstm":
            y = models.apply_dnn(self.spec, params["net"], x)
        else:
            y, h, c = models.lstm_step(self.spec, params["net"], x, *carry)
            carry = (h, c)
        return y * params["y_std"] + params["y_mean"], carry


def dnc_params(model: TrainedModel) -> dict[str, Any]:
    """The controller's params pytree: network weights and normalisers (device arrays)."""

    return {
        "net": from_tensors(model.spec, model.tensors),
        "x_mean": jnp.asarray(model.x_norm.mean),
        "x_std": jnp.asarray(model.x_norm.std),
        "y_mean": jnp.asarray(model.y_norm.mean),
        "y_std": jnp.asarray(model.y_norm.std),
    }


def compile_step(
    ctrl: DNC, params: dict[str, Any], state: FlockState
) -> Callable[[FlockState, tuple], tuple[Array, tuple]]:
    """The control step for ``state``'s shapes, compiled now, the weights built in.

    For a deployment loop that calls the controller once per control step: the
    weights and normalisers become constants of the compiled program (no params
    pytree to flatten and transfer at every call), and the program is compiled here,
    not at the first step. The result is called as ``step(state, carry) -> (acc,
    carry)`` with states of the same shapes (``(B, n, d)`` as ``state``; another
    shape is a TypeError) and the carry from ``ctrl.init``. On CPU, also switch JAX's
    asynchronous dispatch off at program start
    (``jax.config.update("jax_cpu_enable_async_dispatch", False)``): handing each
    small step to a worker thread costs more than the step (``benchmarks/dnc.py``).
    """
    fn = jax.jit(lambda s, c: ctrl.step(params, s, c))
    return fn.lower(state, ctrl.init(params, state)).compile()


def check_compatible(model: TrainedModel, scenario: Scenario, agents: int, where: str) -> None:
    """ConfigError (one line) unless ``model`` can drive ``agents`` agents in ``scenario``."""
    if model.scenario != scenario.name:
        raise ConfigError(
            f"model {where!r} was trained on scenario {model.scenario!r}, not {scenario.name!r}"
        )
    want = feature_size(scenario, model.neighbors, model.encoding)
    if model.spec.inputs != want or model.spec.outputs != scenario.dim:
        raise ConfigError(
            f"model {where!r} takes {model.spec.inputs} features / {model.spec.outputs}D, "
            f"scenario {scenario.name!r} gives {want} / {scenario.dim}D"
        )
    if model.encoding == "tokens":
        if model.spec.hazard_tokens != hazard_tokens(scenario):
            raise ConfigError(
                f"model {where!r} takes {model.spec.hazard_tokens} world tokens, scenario "
                f"{scenario.name!r} gives {hazard_tokens(scenario)}"
            )
        # A set model takes any flock of two or more (fewer neighbours: padding tokens).
        if agents < 2:
            raise ConfigError(f"model {where!r} needs at least 2 agents per flock")
    elif agents <= model.neighbors:
        raise ConfigError(f"model {where!r} needs more than {model.neighbors} agents per flock")


def make_dnc(model: TrainedModel, scenario: Scenario, amax: float) -> tuple[DNC, dict[str, Any]]:
    """The controller and its params for an in-memory ``model`` (no compatibility check)."""
    ctrl = DNC(
        model.spec, scenario, model.encoding, model.neighbors, float(amax), radius=model.radius
    )
    return ctrl, dnc_params(model)


ENSEMBLE_SEP = "+"
"""Joins an ensemble's model folders (or shipped names) in ``cfg.model``."""


def member_models(model: str) -> list[str]:
    """The model folders (or shipped names) of ``model``: ``"A+B+C"`` -> ``[A, B, C]``,
    a shipped ensemble (``obstacles-set``, unless a folder of that name exists) -> its
    catalogue members, a single model (or an existing folder whose name holds ``+``)
    -> ``[model]``."""
    if Path(model).exists():
        return [model]
    if ENSEMBLE_SEP not in model:
        return list(ensemble_members(model)) or [model]
    parts = [p.strip() for p in model.split(ENSEMBLE_SEP)]
    if not all(parts):
        raise ConfigError(f"ensemble {model!r} has an empty member (A+B+C)")
    return parts


def make_ensemble(
    members: list[TrainedModel], scenario: Scenario, amax: float, names: list[str]
) -> tuple[DNC, dict[str, Any]]:
    """The controller averaging ``members`` (same spec, encoding and neighbourhood)."""
    first = members[0]
    for name, m in zip(names[1:], members[1:], strict=True):
        if (m.spec, m.encoding, m.neighbors, m.radius) != (
            first.spec,
            first.encoding,
            first.neighbors,
            first.radius,
        ):
            raise ConfigError(
                f"ensemble members differ: {names[0]!r} is {first.spec.arch} with "
                f"{first.spec.inputs} features ({first.encoding}, {first.neighbors} "
                f"neighbours), {name!r} is {m.spec.arch} with {m.spec.inputs} "
                f"({m.encoding}, {m.neighbors})"
            )
    ctrl, params = make_dnc(first, scenario, amax)
    if len(members) == 1:
        return ctrl, params
    rest = [dnc_params(m) for m in members[1:]]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), params, *rest)
    return dataclasses.replace(ctrl, members=len(members)), stacked


@register_controller("dnc")
def _make_dnc(cfg: RunConfig, scenario: Scenario) -> tuple[DNC | MessageDNC, dict[str, Any]]:
    if not cfg.model:
        raise ConfigError("controller dnc needs a trained model: --model MODEL")
    names = member_models(cfg.model)
    members = [load_model(name) for name in names]
    for name, model in zip(names, members, strict=True):
        check_compatible(model, scenario, cfg.scenario.agents, name)
    # A message-passing model (arch "message") flies alone, as MessageDNC.
    message = [n for n, m in zip(names, members, strict=True) if m.spec.arch == MESSAGE_ARCH]
    if message and len(members) > 1:
        raise ConfigError(
            f"model {message[0]!r} is a message-passing model: it flies alone, not in an "
            f"ensemble ({cfg.model!r})"
        )
    if message:
        return message_model(members[0], scenario, cfg.plant.amax)
    return make_ensemble(members, scenario, cfg.plant.amax, names)
