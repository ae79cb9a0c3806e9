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
(zeros at the start) or ``()`` without one. Not yet registered as a controller name: a
study builds it with :func:`make_message` (docs/message_passing.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp

from neuroflock.core.state import Array, FlockState, bound_norm
from neuroflock.learning import message
from neuroflock.learning.message import MessageSpec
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

    def init(self, params: dict[str, Any], state: FlockState) -> Array | tuple:
        if not self.spec.carry:
            return ()
        return jnp.zeros((state.batch, state.agents, self.spec.width), jnp.float32)

    def graph(self, state: FlockState) -> tuple[Array, Array]:
        """Raw set features ``(B, n, F)`` and the kNN ``(B, n, k)`` they were built from."""
        feats = encode_tokens(state, self.scenario, self.spec.tokens, self.radius)
        # The same kNN as encode_tokens' (deterministic: ties by lower index).
        idx = knn(state.pos, min(self.spec.tokens, state.agents - 1)).astype(jnp.int32)
        return feats, idx

    def step(
        self, params: dict[str, Any], state: FlockState, carry: Array | tuple
    ) -> tuple[Array, Array | tuple]:
        """Bounded accelerations ``(B, n, d)`` and the new carry."""
        feats, idx = self.graph(state)
        y, new = self.network(params, feats, idx, carry)
        return bound_norm(y, self.amax), (() if new is None else new)

    def network(
        self, params: dict[str, Any], feats: Array, idx: Array, carry: Array | tuple
    ) -> tuple[Array, Array | None]:
        """Unbounded accelerations ``(B, n, d)`` from raw features and the kNN."""
        x = (feats - params["x_mean"]) / params["x_std"]
        c = carry if self.spec.carry else None
        y, new = message.apply(self.spec, params["net"], x, idx, c)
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
