"""Scenario registry: ``get_scenario(name)``; the paper's four 2D scenarios and 3D ones."""

from neuroflock.scenarios.base import (
    Scenario,
    get_scenario,
    initial_state,
    register_scenario,
    scenario_names,
)

BASIC = register_scenario(
    Scenario(
        "basic",
        2,
        "J1",
        terms=("cohesion", "separation"),
        description="basic flocking: cohesion + separation (Eq. 10a)",
    )
)
COLLISION = register_scenario(
    Scenario(
        "collision",
        2,
        "J2",
        terms=("cohesion", "collision"),
        description="flocking with collision avoidance (Eq. 10b)",
    )
)
OBSTACLES = register_scenario(
    Scenario(
        "obstacles",
        2,
        "J3",
        terms=("cohesion", "collision", "obstacle", "target"),
        has_obstacles=True,
        has_target=True,
        description="obstacle avoidance with target seeking (Eq. 10c)",
    )
)
PREDATOR = register_scenario(
    Scenario(
        "predator",
        2,
        "J4",
        terms=("cohesion", "collision", "predator"),
        has_predator=True,
        description="predator avoidance (Eq. 10d)",
    )
)
BASIC3D = register_scenario(
    Scenario(
        "basic3d",
        3,
        "J1",
        terms=("cohesion", "separation"),
        description="3D basic flocking (paper Sec. V)",
    )
)
COLLISION3D = register_scenario(
    Scenario(
        "collision3d",
        3,
        "J2",
        terms=("cohesion", "collision"),
        description="3D flocking with collision avoidance",
    )
)

__all__ = ["Scenario", "get_scenario", "initial_state", "register_scenario", "scenario_names"]
