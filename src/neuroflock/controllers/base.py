"""One controller protocol for teacher and student (STYLE.md item 3).

A controller is a hashable object (so it can be a static argument of ``jax.jit``)
with two pure functions of its parameters (a pytree of arrays: network weights,
or ``()``), the flock's state and the controller's carried state (an MPC warm
start, an LSTM's (h, c), or ``()``):

- ``init(params, state) -> carry``
- ``step(params, state, carry) -> (acc, carry)`` with ``acc`` shaped ``(B, n, d)``.

The closed-loop runner bounds ``acc`` by ``amax`` before the plant sees it, so a
controller cannot exceed the plant's limits. Optionally, a controller whose step reads
the flock's kNN declares ``knn_slots`` (how many) and takes it as
``step(..., idx=(B, n, K))``: the safety filter then computes one kNN for both.
Controllers are built by name from a :class:`~neuroflock.core.config.RunConfig`
through :func:`make_controller`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from neuroflock.controllers.disturbance import compensate
from neuroflock.controllers.perturb import wrap_command, wrap_observation
from neuroflock.controllers.safety import wrap
from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState
from neuroflock.scenarios import Scenario

Params = Any
Carry = Any


class Controller(Protocol):
    """Pure, batched outer-loop controller; see the module docstring."""

    name: str

    def init(self, params: Params, state: FlockState) -> Carry: ...

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]: ...


Factory = Callable[[RunConfig, Scenario], tuple[Controller, Params]]
_REGISTRY: dict[str, Factory] = {}


def register_controller(name: str) -> Callable[[Factory], Factory]:
    """Decorator: register ``factory(cfg, scenario) -> (controller, params)`` as ``name``."""

    def wrap(factory: Factory) -> Factory:
        if name in _REGISTRY:
            raise ValueError(f"controller {name!r} registered twice")
        _REGISTRY[name] = factory
        return factory

    return wrap


def controller_names() -> list[str]:
    return sorted(_REGISTRY)


def make_controller(cfg: RunConfig, scenario: Scenario) -> tuple[Controller, Params]:
    """Build the controller ``cfg.controller`` for ``scenario``; ConfigError if unknown.

    With ``cfg.safety.filter`` other than ``none`` it comes wrapped in the safety
    filter (:class:`neuroflock.controllers.safety.SafetyFiltered`), and with a
    ``cfg.perturb`` level above 0 in the perturbation wrappers
    (:mod:`neuroflock.controllers.perturb`); every wrapper has the same protocol.
    """
    try:
        factory = _REGISTRY[cfg.controller]
    except KeyError:
        raise ConfigError(
            f"unknown controller {cfg.controller!r} (known: {', '.join(controller_names())})"
        ) from None
    controller, params = factory(cfg, scenario)
    # Perturbed observations feed the controller; the filter (which senses the true
    # state: docs/robustness.md) checks its command; a disturbance observer subtracts
    # its estimate from what the filter passed; the plant adds the disturbance.
    controller, params = wrap_observation(controller, params, cfg)
    controller, params = compensate(wrap(controller, cfg, scenario), params, cfg)
    return wrap_command(controller, params, cfg)
