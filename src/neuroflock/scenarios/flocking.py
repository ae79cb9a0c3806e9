"""The paper's flocking scenarios without world objects: basic (Eq. 10a) and collision
avoidance (Eq. 10b), in 2D and in 3D (paper Sec. V).

Their worlds hold only the agents, so they use the default layout, the agents' own
feature blocks (position and velocity per neighbour slot) and the flocking table.
"""

from __future__ import annotations

from neuroflock.scenarios.base import Scenario, register_scenario

BASIC = register_scenario(
    Scenario(
        "basic",
        2,
        terms=("cohesion", "separation"),
        description="basic flocking: cohesion + separation (Eq. 10a)",
    )
)
COLLISION = register_scenario(
    Scenario(
        "collision",
        2,
        terms=("cohesion", "collision"),
        description="flocking with collision avoidance (Eq. 10b)",
    )
)
BASIC3D = register_scenario(
    Scenario(
        "basic3d",
        3,
        terms=("cohesion", "separation"),
        description="3D basic flocking (paper Sec. V)",
    )
)
COLLISION3D = register_scenario(
    Scenario(
        "collision3d",
        3,
        terms=("cohesion", "collision"),
        description="3D flocking with collision avoidance",
    )
)
