"""Scenario registry: ``get_scenario(name)``; the paper's four 2D scenarios and 3D ones.

One module per scenario family: :mod:`~neuroflock.scenarios.flocking` (basic,
collision, 2D and 3D), :mod:`~neuroflock.scenarios.obstacle_avoidance` (obstacles and
target), :mod:`~neuroflock.scenarios.predator_avoidance` (predator). A scenario of
one's own: ``docs/scenarios.md``.
"""

from neuroflock.scenarios import flocking, obstacle_avoidance, predator_avoidance
from neuroflock.scenarios.base import (
    Layout,
    Scenario,
    WorldElement,
    get_scenario,
    initial_state,
    load_scenario_module,
    register_scenario,
    scenario_names,
    scenario_of,
    world_metric_inputs,
)

BUILT_IN = (flocking, obstacle_avoidance, predator_avoidance)
"""The modules of the built-in scenarios (each registers its scenarios when imported)."""

__all__ = [
    "Layout",
    "Scenario",
    "WorldElement",
    "get_scenario",
    "initial_state",
    "load_scenario_module",
    "register_scenario",
    "scenario_names",
    "scenario_of",
    "world_metric_inputs",
]
