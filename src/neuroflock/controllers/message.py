"""The message-passing controller (issue #41): the set model's view plus learned messages.

Per control step every agent builds the set controller's tokens
(:func:`neuroflock.learning.tokens.encode_tokens`: its K nearest, those within
``radius`` or among the floor's nearest in view), then runs
:class:`neuroflock.learning.message.MessageNet`'s M rounds of message exchange over the
same kNN (computed once per step, reused by every round), and applies

.. math::
    a_i = \\mathrm{bound}_{\\bar a}\\big(\\sigma_y \\odot f_\\theta((x_i - \\mu_x) / \\sigma_x,
          \\mathcal{N}_i, c_i) + \\mu_y\\big)

with the set model's normalisers. The carry is the agents' message states ``(B, n, W)``
(zeros at the start) or ``()`` without one. A model folder of arch ``message``
(:mod:`neuroflock.learning.modelio`) flies as ``--controller dnc --model FOLDER``: the
dnc factory builds it with :func:`message_model`; a study builds one in memory with
:func:`make_message` (docs/message_passing.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from neuroflock.core.state import Array, FlockState, bound_norm
from neuroflock.learning import message
from neuroflock.learning.message import MessageSpec
from neuroflock.learning.models import to_tensors
from neuroflock.learning.modelspec import Normalizer, TrainedModel
from neuroflock.learning.tokens import encode_tokens
from neuroflock.scenarios import Scenario
from neuroflock.spatial.neighbors import knn


@dataclass(frozen=True)
class MessageDNC:
    """A learned message-passing controller; params from :func:`message_params`."""

    spec: MessageSpec
    scenario: Scenario
    radius: float
    amax: float
    name: str = "message"

    @property
    def exchanges(self) -> bool:
        """Its agents exchange messages: a wrapper that builds per-agent local views
        (``controllers/perturb.py``) cannot run it (see :func:`wrap_observation`)."""
        return True

    def init(self, params: dict[str, Any], state: FlockState) -> Array | tuple:
        if not self.spec.carry:
            return ()
        return jnp.zeros((state.batch, state.agents, self.spec.width), jnp.float32)

    def graph(self, state: FlockState) -> tuple[Array, Array]:
        """Raw set features ``(B, n, F)`` and the kNN ``(B, n, k)`` they were built from."""
        # One kNN for the tokens and the rounds (at 10,000 agents it is most of the step).
        idx = knn(state.pos, min(self.spec.tokens, state.agents - 1)).astype(jnp.int32)
        feats = encode_tokens(state, self.scenario, self.spec.tokens, self.radius, neighbours=idx)
        return feats, idx

    def step(
        self,
        params: dict[str, Any],
        state: FlockState,
        carry: Array | tuple,
        links: Array | None = None,
    ) -> tuple[Array, Array | tuple]:
        """Bounded accelerations ``(B, n, d)`` and the new carry (``links``: the
        messages received, ``(M, B, n, min(K, n - 1))``; None: all)."""
        feats, idx = self.graph(state)
        y, new = self.network(params, feats, idx, carry, links)
        return bound_norm(y, self.amax), (() if new is None else new)

    def network(
        self,
        params: dict[str, Any],
        feats: Array,
        idx: Array,
        carry: Array | tuple,
        links: Array | None = None,
    ) -> tuple[Array, Array | None]:
        """Unbounded accelerations ``(B, n, d)`` from raw features and the kNN
        (``links``: the messages received, :class:`~neuroflock.learning.message.MessageNet`)."""
        x = (feats - params["x_mean"]) / params["x_std"]
        c = carry if self.spec.carry else None
        y, new = message.apply(self.spec, params["net"], x, idx, c, links)
        return y * params["y_std"] + params["y_mean"], new


def message_params(
    net: dict[str, Any], x_norm: tuple[Any, Any], y_norm: tuple[Any, Any]
) -> dict[str, Any]:
    """The controller's params: network arrays and the ``(mean, std)`` normalisers."""
    return {
        "net": net,
        "x_mean": jnp.asarray(x_norm[0], jnp.float32),
        "x_std": jnp.asarray(x_norm[1], jnp.float32),
        "y_mean": jnp.asarray(y_norm[0], jnp.float32),
        "y_std": jnp.asarray(y_norm[1], jnp.float32),
    }


def make_message(spec: MessageSpec, scenario: Scenario, radius: float, amax: float) -> MessageDNC:
    """The controller object (static; hashable for ``jax.jit``)."""
    return MessageDNC(spec, scenario, float(radius), float(amax))


def message_model(
    model: TrainedModel, scenario: Scenario, amax: float
) -> tuple[MessageDNC, dict[str, Any]]:
    """The controller and its params for a loaded model of arch ``message`` (its radius
    from ``features.radius``; compatibility with ``scenario`` checked by the caller)."""
    spec = model.spec
    if not isinstance(spec, MessageSpec):
        raise TypeError(f"not a message-passing model: {spec}")
    net = message.from_tensors(spec, model.tensors)
    norms = ((model.x_norm.mean, model.x_norm.std), (model.y_norm.mean, model.y_norm.std))
    return make_message(spec, scenario, model.radius, amax), message_params(net, *norms)


def to_model(
    ctrl: MessageDNC, params: dict[str, Any], plant: Any, meta: dict[str, Any] | None = None
) -> TrainedModel:
    """The in-memory model file of ``ctrl`` flown with ``params`` (:func:`message_params`):
    tensors named as :meth:`MessageSpec.tensor_shapes`, the normalisers (std floor
    1e-3, as the study fits them), ``features`` (tokens, K, F, the radius),
    ``scenario``, ``plant`` (``dt``, ``eta``, ``vmax``, ``amax`` of ``plant``, a
    PlantConfig), ``messages`` (rounds, width, float32, the bytes an agent sends per
    control step) and the sections of ``meta`` (``provenance``, ``training``, ...).
    Save it with :func:`neuroflock.learning.modelio.save_model`."""
    s = ctrl.spec

    def norm(key: str) -> Normalizer:
        mean, std = (np.asarray(params[f"{key}_{m}"], np.float32) for m in ("mean", "std"))
        return Normalizer(mean, std, 1e-3)

    doc = {
        "features": {
            "encoding": "tokens",
            "neighbors": s.tokens,
            "size": s.inputs,
            "radius": ctrl.radius,
        },
        "scenario": {"name": ctrl.scenario.name, "dim": s.outputs},
        "messages": {
            "rounds": s.rounds,
            "width": s.width,
            "dtype": "float32",
            "bytes_per_step": s.bytes_per_step,
        },
        "plant": {
            "dt": float(plant.dt),
            "eta": int(plant.eta),
            "vmax": float(plant.vmax),
            "amax": float(plant.amax),
        },
        **(meta or {}),
    }
    return TrainedModel(s, to_tensors(params["net"]), norm("x"), norm("y"), doc)
