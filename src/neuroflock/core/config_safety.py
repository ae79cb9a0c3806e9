"""The ``[safety]`` and ``[perturb]`` sections of a run config (re-exported by
:mod:`neuroflock.core.config`, where every other section lives)."""

from __future__ import annotations

from dataclasses import dataclass

from neuroflock.core.errors import ConfigError
from neuroflock.core.fields import check_fields, setting

SAFETY_FILTERS: tuple[str, ...] = ("none", "cbf")
SAFETY_SENSING: tuple[str, ...] = ("exact", "agent")
"""What the safety filter senses (``safety.sensing``)."""
PERTURB_MAX_LEVEL = 1e3
"""Largest noise SD and actuation/wind fraction: beyond, a float32 position is noise."""
"""Safety filters around the controller (:mod:`neuroflock.controllers.safety`)."""


@dataclass(frozen=True)
class SafetyConfig:
    """The safety filter that wraps any controller (docs/safety.md)."""

    filter: str = setting("none", choices=SAFETY_FILTERS)
    """none, or cbf: each agent takes the closest acceleration that keeps its braking
    barrier of every pair and obstacle (and, best effort, the predator) non-negative."""
    margin: float = 0.05
    """delta, > 0: the barrier keeps dmin + delta (length); it must exceed the largest
    dip between control steps and float round-off (docs/safety.md)."""
    gamma: float = 1.0
    """Largest fraction of a non-negative barrier given up per control step, in (0, 1]
    (1: only h >= 0 at the next step, the least invasive)."""
    neighbors: int = 0
    """Neighbour slots per agent, nearest first, within the sensing radius; steps where
    one more agent was in range count as uncertified. 0 (default): 12 in 2D, 24 in 3D
    (a tight 3D flock has more than 12 agents within reach: with 12, basic3d-set left
    18% of its agent-steps uncertified, with 24 none; docs/safety.md)."""
    iterations: int = 30
    """Dual gradient iterations of the per-agent QP (>= 1); the answer is checked exactly."""
    predator_headway: float = 3.0
    """Time headway of the predator barrier d - dpred_min - headway * closing speed (>= 0);
    best effort, no guarantee: 3 gave the fewest PC on predator-dnn (docs/safety.md)."""
    predator_gamma: float = 0.3
    """Fraction of the predator barrier given up per control step, in (0, 1]."""
    wind_bound: float = setting(0.0, ge=0, lt=1)
    """Bound on the disturbance acceleration (wind, bias) on each agent, as a fraction
    of amax, in [0, 1): the filter brakes with amax (1 - bound) and cancels its measured
    disturbance with the rest (docs/safety.md); 0: still air assumed (today's filter)."""
    sensing: str = setting("exact", choices=SAFETY_SENSING)
    """exact: the filter reads the true state (its own range sensor); agent: each
    agent's perturbed local view (noise, delay, its prediction), with margins from the
    bounds of docs/safety.md."""
    noise_bound: float = setting(3.0, ge=0, le=PERTURB_MAX_LEVEL)
    """sensing = agent: the largest sensing noise the margins cover, in SDs of
    perturb.pos_noise and perturb.vel_noise (a Gaussian draw exceeds it with
    probability exp(-bound^2 / 2) per neighbour and step in 2D)."""


SAFETY_MAX_SLOTS = 64
"""Most neighbour slots of the safety filter (each agent holds a constraint per slot)."""
PERTURB_MAX_DELAY = 1000
"""Most control steps of sensing delay (the buffer holds delay + 1 states)."""
PREDICTORS: tuple[str, ...] = (
    "none",
    "constant_velocity",
    "constant_acceleration",
    "relative_velocity",
)
"""Delay compensation (:mod:`neuroflock.controllers.latency`)."""


@dataclass(frozen=True)
class PerturbConfig:
    """Sensing and actuation perturbations (:mod:`neuroflock.controllers.perturb`,
    docs/robustness.md). Applied between the world and the controller, never to the
    true state the metrics read; every level 0 (the default) leaves runs bit-identical."""

    pos_noise: float = setting(0.0, ge=0, le=PERTURB_MAX_LEVEL)
    """SD of each sensed neighbour's (and hazard's) position, per observer and control
    step [length], >= 0."""
    vel_noise: float = setting(0.0, ge=0, le=PERTURB_MAX_LEVEL)
    """SD of each sensed neighbour's velocity [length / time], >= 0."""
    delay: int = setting(0, ge=0, le=PERTURB_MAX_DELAY)
    """Observations this many control steps old (the initial state until then), >= 0."""
    dropout: float = setting(0.0, ge=0, lt=1)
    """Probability that a sensed neighbour (obstacle, predator) is lost for a control
    step, in [0, 1); the agent itself is never lost."""
    actuation: float = setting(0.0, ge=0, le=PERTURB_MAX_LEVEL)
    """SD of the actuation noise per component, as a fraction of amax, >= 0."""
    wind: float = setting(0.0, ge=0, le=PERTURB_MAX_LEVEL)
    """Magnitude of a uniform wind acceleration per flock, as a fraction of amax, >= 0."""
    wind_tau: float = setting(0.0, ge=0, le=PERTURB_MAX_LEVEL)
    """Correlation time of the wind's direction [time]; 0: constant direction."""
    hazards: bool = True
    """Obstacles and the predator are sensed with the same noise, delay and dropout."""
    view: int = setting(16, ge=1, le=SAFETY_MAX_SLOTS)
    """Neighbours in each agent's local view (the candidates it senses), >= 1."""
    seed: int = setting(0, ge=0)
    """Seed of the perturbations, mixed with the run's seed and index, >= 0."""
    predict: str = setting("none", choices=PREDICTORS)
    """Delay compensation: none, or constant_velocity (neighbours and hazards moved on by
    their sensed velocity times their age; an agent's own state, and every state a
    centralized controller reads, rolled through the plant with its own last commands)."""
    observer: float = setting(0.0, ge=0, le=1)
    """Gain of each agent's disturbance observer (wind, actuation bias), fed forward, in
    [0, 1]: the fraction of the measured residual taken per control step; 0: none."""


def check_perturb(q: PerturbConfig, plant_kind: str = "point") -> PerturbConfig:
    """Ranges of a ``[perturb]`` section (ConfigError with one line); returns ``q``."""
    check_fields(q, "perturb")
    if plant_kind != "point" and (q.actuation > 0 or q.wind > 0):
        raise ConfigError(
            "perturb.actuation and perturb.wind act on the point-mass plant only "
            f"(plant.kind is {plant_kind!r}); sensing noise, delay and dropout work with any"
        )
    if plant_kind != "point" and (q.predict != "none" or q.observer > 0):
        raise ConfigError(
            "perturb.predict and perturb.observer model the point-mass plant only "
            f"(plant.kind is {plant_kind!r})"
        )
    return q


SAFETY_MAX_ITERATIONS = 10_000
"""Most dual iterations per control step (a loop count: beyond, a step takes seconds)."""
SAFETY_MAX_LENGTH = 1e6
"""Largest safety margin (length) and predator headway (time): float32 positions."""


def check_safety(s: SafetyConfig) -> None:
    if not 0 < s.margin <= SAFETY_MAX_LENGTH:
        raise ConfigError(
            f"safety.margin must be positive and at most {SAFETY_MAX_LENGTH:g}, got {s.margin!r}"
        )
    for name in ("gamma", "predator_gamma"):
        value = getattr(s, name)
        if not 0 < value <= 1:
            raise ConfigError(f"safety.{name} must be in (0, 1], got {value!r}")
    if not (0 <= s.neighbors <= SAFETY_MAX_SLOTS and 1 <= s.iterations <= SAFETY_MAX_ITERATIONS):
        raise ConfigError(
            f"safety.neighbors must be in [0, {SAFETY_MAX_SLOTS}] (0: by dimension) and "
            f"safety.iterations in "
            f"[1, {SAFETY_MAX_ITERATIONS}], got {s.neighbors} and {s.iterations}"
        )
    if not 0 <= s.predator_headway <= SAFETY_MAX_LENGTH:
        raise ConfigError(
            f"safety.predator_headway must be in [0, {SAFETY_MAX_LENGTH:g}], "
            f"got {s.predator_headway!r}"
        )
