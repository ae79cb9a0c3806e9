"""Typed, frozen run configuration: the one source of defaults.

A run is fully described by a :class:`RunConfig`. It is saved beside every output
(``config.toml``) and can be loaded back with :func:`load_config`; the CLI only
overrides fields of a loaded or default config (``section.field=value``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from neuroflock.core.config_safety import (
    PERTURB_MAX_DELAY,
    PERTURB_MAX_LEVEL,
    PREDICTORS,
    SAFETY_FILTERS,
    SAFETY_MAX_ITERATIONS,
    SAFETY_MAX_LENGTH,
    SAFETY_MAX_SLOTS,
    PerturbConfig,
    SafetyConfig,
    check_perturb,
    check_safety,
)
from neuroflock.core.errors import ConfigError
from neuroflock.core.fields import (
    MAX_INT,
    check_fields,
    dumps_toml,
    from_dict,
    override,
    read_toml,
    setting,
    to_dict,
)

__all__ = [
    "MAX_INT",
    "PERTURB_MAX_DELAY",
    "PERTURB_MAX_LEVEL",
    "PREDICTORS",
    "SAFETY_FILTERS",
    "SAFETY_MAX_ITERATIONS",
    "SAFETY_MAX_LENGTH",
    "SAFETY_MAX_SLOTS",
    "PerturbConfig",
    "SafetyConfig",
    "check_fields",
    "check_perturb",
    "dumps_toml",
    "from_dict",
    "override",
    "to_dict",
]


@dataclass(frozen=True)
class QuadrotorConfig:
    """Quadrotor model (paper Eq. 11-12, Table IV) and its cascaded PID (SPEC section 1).

    Units are SI (kg, m, s, rad): one time unit of the runner is one second. Gains are
    per unit inertia (the attitude PID commands angular accelerations, multiplied by
    Ixx, Iyy, Izz into torques), so they do not change when the inertias do. Design
    and tuned step response: :mod:`neuroflock.plants.quadrotor`.
    """

    mass: float = 0.650
    """Total mass m (kg, Table IV)."""
    ixx: float = 7.5e-3
    """Roll inertia Ixx (kg m^2)."""
    iyy: float = 7.5e-3
    """Pitch inertia Iyy (kg m^2)."""
    izz: float = 1.3e-2
    """Yaw inertia Izz (kg m^2)."""
    jr: float = 6e-5
    """Rotor (propeller) inertia Jr (kg m^2), the gyroscopic term of Eq. 11."""
    arm: float = 0.23
    """Arm length L: rotor centre to centre of gravity (m)."""
    b: float = 3.13e-5
    """Thrust factor b: rotor thrust F_i = b Omega_i^2 (N s^2)."""
    d: float = 7.5e-7
    """Drag factor d: rotor drag moment Q_i = d Omega_i^2 (N m s^2)."""
    g: float = 9.81
    """Gravitational acceleration (m / s^2)."""
    omega_max: float = 320.0
    """Largest rotor speed (rad/s); 4 b omega_max^2 = 12.8 N = 2.01 x hover thrust m g."""
    omega_r: str = "signed"
    """Gyroscopic rotor speed: signed (O2 + O4 - O1 - O3) or sum (the paper's O1+..+O4)."""
    substeps: int = 10
    """RK4 inner steps (= PID updates) per time step dt: dt / 10 = 0.01 s by default."""
    tilt_max: float = 30.0
    """Largest commanded tilt of the thrust from vertical (degrees); bounds roll and pitch."""
    min_lift: float = 0.2
    """Smallest commanded vertical specific force, as a fraction of g (never free fall)."""
    vel_p: float = 2.0
    """Outer loop: P gain on the velocity error to the reference point mass (1/s)."""
    vel_i: float = 0.5
    """Outer loop: I gain on the velocity error, i.e. P on the position error (1/s^2)."""
    vel_err_max: float = 0.5
    """Anti-windup: the reference is kept within this speed of the quadrotor's (m/s)."""
    pos_err_max: float = 0.5
    """Anti-windup: the reference is kept within this distance of the quadrotor (m)."""
    att_p: float = 625.0
    """Inner loop: roll/pitch P gain (1/s^2; natural frequency sqrt(att_p) rad/s)."""
    att_i: float = 50.0
    """Inner loop: roll/pitch I gain (1/s^3)."""
    att_d: float = 45.0
    """Inner loop: roll/pitch D gain on the measured rate (1/s; damping att_d/(2 sqrt(att_p)))."""
    yaw_p: float = 64.0
    """Inner loop: yaw P gain (1/s^2); the yaw set point is 0."""
    yaw_i: float = 0.0
    """Inner loop: yaw I gain (1/s^3)."""
    yaw_d: float = 16.0
    """Inner loop: yaw D gain on the measured rate (1/s)."""
    int_max: float = 0.02
    """Anti-windup: bound on each attitude error integral (rad s)."""


TRAIN_SEED = 1
"""Default seed of training data (``generate``); evaluation uses ``RunConfig.seed`` = 0,
so no evaluated initial state was seen in training."""


@dataclass(frozen=True)
class PlantConfig:
    """Agent dynamics (SPEC section 1)."""

    kind: str = "point"
    """Plant model: ``point`` (double integrator, paper Eq. 1) or ``quadrotor``."""
    dt: float = 0.1
    """Simulation time step (time units)."""
    eta: int = 3
    """Time steps per control step: an acceleration is held for ``eta`` steps."""
    vmax: float = 2.0
    """Speed bound (norm, length / time unit)."""
    amax: float = 1.5
    """Acceleration bound (norm, length / time unit^2)."""
    quad: QuadrotorConfig = field(default_factory=QuadrotorConfig)
    """Quadrotor parameters and PID gains (used when ``kind`` is ``quadrotor``)."""

    @property
    def control_dt(self) -> float:
        """Duration of one control step in time units (``eta * dt``)."""
        return self.eta * self.dt


@dataclass(frozen=True)
class ScenarioConfig:
    """Everything about a run's world except the controller (SPEC section 2)."""

    name: str = "basic"
    """Registered scenario: basic, collision, obstacles, predator, basic3d, collision3d, or
    one registered by ``module``."""
    module: str = ""
    """A scenario of one's own: the Python file (``.py``) or importable module that
    registers it (``docs/scenarios.md``); empty for the built-in scenarios."""
    agents: int = 30
    """Number of agents n per flock."""
    obstacles: int = 5
    """Number of obstacles (used by scenarios with obstacles only)."""
    dmin: float = 2.0
    """Minimum inter-agent and agent-obstacle distance (collision threshold)."""
    dpred_min: float = 4.0
    """Minimum agent-predator distance."""
    r: float = 6.0
    """Interaction radius: separation cutoff of J1 and the fragmentation graph's edge length."""
    box: float = 0.0
    """Side of the initial position box, > 0; 0 (the only other value) means automatic:
    30 for n <= 35, else 30*sqrt(n/30)."""
    vel_low: float = 0.0
    """Lower bound of each initial velocity component."""
    vel_high: float = 1.0
    """Upper bound of each initial velocity component."""
    predator_factor: float = 1.25
    """Predator's vmax and amax relative to the agents' (fp)."""
    predator_distance: float = 50.0
    """Predator's initial distance from the flock centre."""
    target_distance: float = 70.0
    """Target distance from the origin along the mean initial drift direction (1, 1)."""
    target_radius: float = 5.0
    """The flock has reached the target when its centroid is within this distance."""

    def box_side(self) -> float:
        """Side of the initial position box (same density as 30 agents in 30 x 30)."""
        if self.box > 0:
            return self.box
        return 30.0 if self.agents <= 35 else 30.0 * math.sqrt(self.agents / 30.0)


@dataclass(frozen=True)
class ReynoldsConfig:
    """Reynolds boids over the N nearest neighbours: a distributed rule-based baseline."""

    neighbors: int = 5
    """Neighbourhood size N; a flock of n <= N agents uses its n - 1 others (an agent
    cannot have more neighbours than there are other agents)."""
    separation: float = 1.5
    """Weight of the separation rule sum_j (p_i - p_j) / |p_ij|^2."""
    cohesion: float = 0.3
    """Weight of the cohesion rule (mean neighbour position - own position)."""
    alignment: float = 3.0
    """Weight of the alignment rule (mean neighbour velocity - own velocity)."""


RULES: tuple[str, ...] = ("fixed", "adaptive", "adam")
"""The solver's step rules (:mod:`neuroflock.controllers.solver`)."""

PENALTY_FORMS: tuple[str, ...] = ("exact", "smooth", "eps")
"""Penalty forms of the constraint terms (:func:`neuroflock.costs.terms.penalty`)."""

PREDATOR_CENTROIDS: tuple[str, ...] = ("sensed", "flock")
"""The centroid DMPC's predicted predator chases (:class:`MPCConfig.predator_centroid`)."""

PREDATOR_MODELS: tuple[str, ...] = ("pursuit", "constant_velocity")
"""The predator inside an MPC's prediction (:class:`MPCConfig.predator_model`)."""

GRADIENTS: tuple[str, ...] = ("analytic", "autodiff")
"""Gradients of the MPC objective (:class:`MPCConfig.gradient`)."""


@dataclass(frozen=True)
class MPCConfig:
    """A model-predictive controller: objective weights, horizon and solver (SPEC section 3).

    The paper leaves r, omega_t, lambda, T, the penalty form and the solver open. The
    defaults are CMPC's, chosen by closed-loop results (30 agents, 100 time units) on
    calibration seeds 1000+ (``studies/calibrate.py``); the comparison tables are in
    ``docs/mpc.md``. DMPC's defaults (:func:`_dmpc_default`) differ where stated there.
    """

    omega: float = 2000.0
    """Separation weight of J1 (paper: 2000 for CMPC, 30 for DMPC; ours 150 for DMPC).
    Every objective weight (omega, rho, omega_t, lam) is in [0, :data:`MAX_WEIGHT`]."""
    r: float = setting(3.75, inf_ok=True)
    """Separation cutoff, > 0: 3.75 gives CMPC Table I's final diameter (22.1 vs 22.0 on
    40 runs); inf is allowed and means no cutoff (paper Eq. 8, DMPC's default)."""
    smooth_cutoff: bool = True
    """Separation term max(1/d^2 - 1/r^2, 0): the paper's hard cutoff jumps, parking pairs at r."""
    separation_all: bool = True
    """Keep omega J_sep in J2-J4 (Eq. 10b-d drop it): else J2 packs at dmin, D 12 (paper: 21.4)."""
    rho: float = 1e5
    """Penalty weight of J2-J4 (the paper's)."""
    penalty_form: str = setting("exact", choices=PENALTY_FORMS)
    """exact (paper's 2-norm), smooth (squared) or eps: exact has the fewest OC/PC (docs/mpc.md)."""
    omega_t: float = 10.0
    """Target weight of J3 (authors' value)."""
    lam: float = 1.0
    """Control-effort weight lambda (authors' effective value)."""
    horizon: int = 6
    """Prediction horizon T in control steps (authors: 6)."""
    iterations: int = 25
    """Gradient iterations per control step: more rotate flocks (VC) and cost time; fewer hit OC."""
    rule: str = setting("adam", choices=RULES)
    """Step rule fixed, adaptive or adam: adam (scale-free under rho = 1e5); fixed is too slow
    to contract the flock, adaptive (the authors') fragments it."""
    step: float = 0.04
    """First step, > 0 and finite (adam: acceleration units per iteration): 0.03 lets OC
    through, 0.05 rotates. A huge step is allowed: its iterates land on |a| = amax."""
    decay: float = 0.1
    """Last step / first step (geometric), in (0, 1]: big early steps dodge obstacles,
    late ones settle (1: constant step; a growing step would never settle)."""
    tol: float = 0.0
    """Stop early once no acceleration changes by more than tol in an iteration (0: never);
    >= 0."""
    warm_start: bool = True
    """Start from the previous solution shifted by one control step."""
    neighbors: int = 5
    """DMPC: the N nearest agents are always neighbours (the floor of the neighbourhood);
    a flock of n <= N agents uses its n - 1 others."""
    sensing_radius: float = 0.0
    """DMPC: every agent closer than this is a neighbour too (0: the N nearest only)."""
    max_neighbors: int = 24
    """DMPC: neighbour slots per agent, nearest first (caps the sensing neighbourhood);
    at most n - 1 are used in a flock of n agents."""
    cohesion_nearest: bool = False
    """DMPC: cohesion over the N nearest only; separation and collision over every sensed
    neighbour."""
    plan_sharing: bool = False
    """DMPC: predict a neighbour by its last plan shifted one control step, not at constant
    velocity (beyond the paper: neighbours share their plans)."""
    predator_model: str = setting("pursuit", choices=PREDATOR_MODELS)
    """Predator inside the prediction: pursuit (its known rule; CMPC chases the flock's
    centroid, DMPC the one each agent estimates from its neighbourhood) or
    constant_velocity."""
    predator_centroid: str = setting("sensed", choices=PREDATOR_CENTROIDS)
    """DMPC, pursuit: the centroid each agent's predicted predator chases: sensed (itself
    and its sensed neighbours, local information) or flock (every agent of the flock at
    constant velocity: beyond local information, as if the flock shared its centroid)."""
    gradient: str = setting("analytic", choices=GRADIENTS)
    """Gradient of the objective: analytic (hand-derived, fast) or autodiff (jax.vjp, oracle)."""


def _dmpc_default() -> MPCConfig:
    # Paper Eq. 8 (no cutoff) over the agents within a sensing radius of 10, the 5 nearest
    # as a floor: with the 5 nearest alone agents collide with agents just outside them
    # (IC 5%). Averaged over that wider neighbourhood, the paper's omega 30 packs the flock
    # below dmin (D 13); 150 gives Table I's diameter (docs/mpc.md). The predator is
    # predicted by its rule chasing the centroid each agent estimates from its
    # neighbourhood (constant velocity: PC 70%, docs/results.md). The target weight is the
    # authors' DMPC value (their dmpc.conf wt): 10 per agent piles every agent onto g.
    return MPCConfig(omega=150.0, r=math.inf, omega_t=0.1, sensing_radius=10.0)


@dataclass(frozen=True)
class RecordConfig:
    """What a run's trajectory file keeps (``trajectories.npz``). The metrics always
    read every control step, whatever is kept; recording changes no result."""

    every: int = 1
    """Keep every k-th time step, >= 1 (1: every time step, the paper's record; 3 =
    eta: every control step). The last state is always kept."""
    final_only: bool = False
    """Keep only the initial and the final state (and the first control step's
    accelerations): for large flocks whose metrics are all that is wanted."""


@dataclass(frozen=True)
class RunConfig:
    """One closed-loop run of B flocks under one controller."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    controller: str = "reynolds"
    """Registered controller name (reynolds, cmpc, dmpc, dnc)."""
    reynolds: ReynoldsConfig = field(default_factory=ReynoldsConfig)
    cmpc: MPCConfig = field(default_factory=MPCConfig)
    dmpc: MPCConfig = field(default_factory=_dmpc_default)
    runs: int = 1
    """Number of flocks B simulated side by side (one initial state each)."""
    time: float = 100.0
    """Simulated time in time units; K = ceil(time / (eta * dt)) control steps."""
    seed: int = 0
    """Seed of the initial states, >= 0: run i of seed s is drawn from rng([s, i])."""
    first_run: int = 0
    """Index of the first run, >= 0 (lets a batch continue another batch's initial
    states)."""
    model: str = ""
    """Path of a trained model (controller ``dnc`` only; empty for the others)."""
    record: RecordConfig = field(default_factory=RecordConfig)
    """What the trajectory file keeps (output only: not part of a run's identity)."""
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    """The safety filter around the controller (off by default)."""
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    """Sensing and actuation perturbations (none by default)."""

    @property
    def control_steps(self) -> int:
        """K = ceil(time / (eta * dt)), robust to float round-off (100 -> 334)."""
        return math.ceil(round(self.time / self.plant.control_dt, 9))


MAX_OBSTACLES = 100
"""Most obstacles a scenario may have. The paper flies 5 and 10; the seeded layout
sampler fills a band across the flock's path and widens it once that is full, one
rejected candidate at a time: 100 obstacles took 14 s per flock here and 1000 took
116 s with no progress shown (2 cores, under load)."""
MIN_RADIUS = 1e-3
"""Smallest MPC separation radius r: 1 / r^2 overflows float32 below about 1e-19, and
nothing physical in the flock is smaller than a millimetre."""

MAX_WEIGHT = 1e15
"""Largest MPC objective weight (omega, rho, omega_t, lam). The objective and Adam's
squared gradients are float32 (largest 3.4e38): beyond about 1e16 a weight overflows
them, and an overflowing iteration silently moves nowhere (the flock flies
uncontrolled)."""


def _check_mpc(name: str, m: MPCConfig) -> None:
    if m.horizon < 1 or m.iterations < 1:
        raise ConfigError(f"{name}.horizon and {name}.iterations must be at least 1")
    for weight in ("omega", "rho", "omega_t", "lam"):
        value = getattr(m, weight)
        if not 0 <= value <= MAX_WEIGHT:
            raise ConfigError(
                f"{name}.{weight} must be in [0, {MAX_WEIGHT:g}] (float32 overflows "
                f"beyond), got {value!r}"
            )
    if not m.r >= MIN_RADIUS:
        raise ConfigError(f"{name}.r must be at least {MIN_RADIUS:g} (inf: no cutoff), got {m.r!r}")
    if not m.step > 0:
        raise ConfigError(f"{name}.step must be positive, got {m.step!r}")
    if not 0 < m.decay <= 1:
        raise ConfigError(f"{name}.decay must be in (0, 1], got {m.decay!r}")
    if not m.tol >= 0:
        raise ConfigError(f"{name}.tol must be >= 0, got {m.tol!r}")
    if m.neighbors < 1 or m.max_neighbors < m.neighbors:
        raise ConfigError(
            f"{name}.neighbors must be at least 1 and {name}.max_neighbors at least "
            f"{name}.neighbors, got {m.neighbors} and {m.max_neighbors}"
        )
    if not m.sensing_radius >= 0:
        raise ConfigError(f"{name}.sensing_radius must be >= 0, got {m.sensing_radius!r}")


def validate(cfg: RunConfig) -> RunConfig:
    """Check types and ranges; raise :class:`ConfigError` with a one-line message.

    Every field must have its declared type (no bool for a number, no number for a
    string) and every float must be finite unless its field allows ``inf``
    (:func:`~neuroflock.core.fields.setting`).
    Returns ``cfg``.
    """
    check_fields(cfg)
    p, s = cfg.plant, cfg.scenario
    positive = {
        "time": cfg.time,
        "plant.dt": p.dt,
        "plant.vmax": p.vmax,
        "plant.amax": p.amax,
        "scenario.dmin": s.dmin,
        "scenario.r": s.r,
        "scenario.dpred_min": s.dpred_min,
        "scenario.target_radius": s.target_radius,
    }
    for name, value in positive.items():
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ConfigError(f"{name} must be a positive number, got {value!r}")
    if not isinstance(p.eta, int) or p.eta < 1:
        raise ConfigError(f"plant.eta must be a positive integer, got {p.eta!r}")
    if s.agents < 2:
        raise ConfigError(f"scenario.agents must be at least 2, got {s.agents}")
    if cfg.runs < 1:
        raise ConfigError(f"runs must be at least 1, got {cfg.runs}")
    # Seeds feed numpy's SeedSequence, which takes non-negative integers only.
    if cfg.seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {cfg.seed}")
    if cfg.first_run < 0:
        raise ConfigError(f"first_run must be a non-negative integer, got {cfg.first_run}")
    if s.obstacles < 0:
        raise ConfigError(f"scenario.obstacles must be >= 0, got {s.obstacles}")
    if s.box < 0:
        raise ConfigError(f"scenario.box must be positive, or 0 for automatic, got {s.box!r}")
    # Speeds; -0.0 would pass a comparison with 0.0 but not numpy's uniform(low, high).
    if math.copysign(1.0, s.vel_low) < 0 or math.copysign(1.0, s.vel_high) < 0:
        raise ConfigError(
            f"scenario.vel_low and vel_high are speeds (>= 0), got {s.vel_low!r}, {s.vel_high!r}"
        )
    if s.vel_high < s.vel_low:
        raise ConfigError("scenario.vel_high must be >= scenario.vel_low")
    steps = cfg.time / p.control_dt
    # RunConfig.control_steps rounds up; it overflows on an infinite ratio, so test that first.
    if not (math.isfinite(steps) and 1 <= cfg.control_steps <= MAX_INT):
        raise ConfigError(
            f"time / (eta * dt) must give 1 to {MAX_INT} control steps, got {steps:.3g} "
            f"(time {cfg.time!r}, eta {p.eta}, dt {p.dt!r})"
        )
    _check_mpc("cmpc", cfg.cmpc)
    _check_mpc("dmpc", cfg.dmpc)
    if cfg.reynolds.neighbors < 1:
        raise ConfigError("reynolds.neighbors must be at least 1")
    if cfg.record.every < 1:
        raise ConfigError(f"record.every must be at least 1, got {cfg.record.every}")
    if s.obstacles > MAX_OBSTACLES:
        raise ConfigError(
            f"scenario.obstacles must be at most {MAX_OBSTACLES:,}, got {s.obstacles:,} (the "
            "seeded layout sampler needs about 14 s per flock for 100, minutes for more)"
        )
    check_safety(cfg.safety)
    check_perturb(cfg.perturb, cfg.plant.kind)
    if cfg.model and cfg.controller != "dnc":
        raise ConfigError(
            f"model is only used by controller dnc, not {cfg.controller!r} "
            f"(got model {cfg.model!r}; clear it with --set model=)"
        )
    return cfg


OUTPUT_ONLY: tuple[str, ...] = ("record",)
"""RunConfig sections that choose what is written, never what is computed."""


LATER_SECTIONS: tuple[str, ...] = ("safety", "perturb")
"""RunConfig sections added after datasets and reproduce folders were first written:
left out of :func:`run_identity` while at their defaults, so those still match."""
LATER_FIELDS: tuple[tuple[str, str], ...] = (("perturb", "predict"), ("perturb", "observer"))
"""Fields added to a section later, left out of :func:`run_identity` the same way."""


def run_identity(cfg: RunConfig) -> dict[str, Any]:
    """:func:`to_dict` of ``cfg`` without its :data:`OUTPUT_ONLY` sections and without
    the :data:`LATER_SECTIONS` at their defaults: what a dataset, a reproduce stage or a
    cache compares to tell two runs apart (a run that kept every 10th time step
    computed what a run that kept all did)."""
    default = to_dict(RunConfig())
    out = to_dict(cfg)
    for section, key in LATER_FIELDS:
        if out[section][key] == default[section][key]:
            del out[section][key], default[section][key]
    return {
        k: v
        for k, v in out.items()
        if k not in OUTPUT_ONLY and not (k in LATER_SECTIONS and v == default[k])
    }


def load_config(path: str | Path, cls: type = RunConfig) -> Any:
    """Read a TOML config; missing fields take the defaults. Raises ConfigError."""
    return from_dict(cls, read_toml(path))
