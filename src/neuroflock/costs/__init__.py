"""Cost terms of the MPC objectives: a scenario's objective is the sum of its terms.

:mod:`~neuroflock.costs.base` defines :class:`CostTerm` and the registry;
:mod:`~neuroflock.costs.builtin` registers the paper's terms (importing this package
registers them).
"""

from neuroflock.costs import builtin
from neuroflock.costs.base import (
    CostTerm,
    CostWeights,
    Part,
    Planar,
    World,
    agent_cost,
    flock_cost,
    get_term,
    register_term,
    resolve_terms,
    term_names,
)

__all__ = [
    "CostTerm",
    "CostWeights",
    "Part",
    "Planar",
    "World",
    "agent_cost",
    "builtin",
    "flock_cost",
    "get_term",
    "register_term",
    "resolve_terms",
    "term_names",
]
