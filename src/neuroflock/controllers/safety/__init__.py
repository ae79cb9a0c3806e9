"""A minimally invasive safety filter around any controller (issue #28, docs/safety.md).

Each agent replaces its nominal acceleration by (nearly) the closest one in the
2-norm that keeps a discrete-time barrier of every pair, obstacle and (best effort)
predator constraint non-negative, using only what it senses: the positions and
velocities of the agents within its sensing radius, the obstacles, the predator.

Three modules: :mod:`~neuroflock.controllers.safety.barrier` (the braking law, its
segment, the filter's parameters :class:`CBFFilter`),
:mod:`~neuroflock.controllers.safety.fused` (the filter as it runs:
:func:`filter_accelerations`) and :mod:`~neuroflock.controllers.safety.wrapper` (a
controller behind it, :class:`SafetyFiltered`; the ``safety`` config section; the
counts). The per-agent statement of the filter, the oracle of the fused one, lives
with the tests (``tests/safety_reference.py``).
"""

from neuroflock.controllers.safety.barrier import CBFFilter, braking_acc, braking_distance
from neuroflock.controllers.safety.fused import filter_accelerations, filter_slots
from neuroflock.controllers.safety.wrapper import (
    COUNT_KEYS,
    SAFETY_SEP,
    SAFETY_SLOTS,
    SafetyFiltered,
    make_filter,
    safety_summary,
    wrap,
)

__all__ = [
    "COUNT_KEYS",
    "SAFETY_SEP",
    "SAFETY_SLOTS",
    "CBFFilter",
    "SafetyFiltered",
    "braking_acc",
    "braking_distance",
    "filter_accelerations",
    "filter_slots",
    "make_filter",
    "safety_summary",
    "wrap",
]
