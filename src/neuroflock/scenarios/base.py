"""Scenarios: the world of a run, everything but the controller (SPEC section 2).

A :class:`Scenario` is one unit (VMAS's ``BaseScenario`` is the model): its dimension,
the cost terms whose sum is its objective (paper Eq. 10; names registered in
:mod:`neuroflock.costs`), and the :class:`WorldElement` objects its world holds beyond
the agents (obstacles, a predator, a target). Each element says, in its own module,
how it is laid out in an initial state, what it adds to an agent's feature vector,
which metrics apply to it and which table columns report them; generic code (the
sampler, the feature encoder, the metrics, the tables) only loops over a scenario's
elements. Scenarios are registered by name; a user's scenario lives in a Python file
or module of its own, named by ``scenario.module`` in the run config
(:func:`load_scenario_module`), and registers itself with :func:`register_scenario`.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import jax.numpy as jnp
import numpy as np

from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState
from neuroflock.core.trajectory import Trajectory
from neuroflock.scenarios.sampling import (
    run_rng,
    safe_distance,
    sample_positions,
    sample_velocities,
)


@dataclass(frozen=True)
class Layout:
    """What a world element is given to lay out one run (NumPy, outside jit).

    ``rng``: the run's world stream ``rng([seed, run, 1])`` (shared by the elements,
    drawn from in the scenario's element order); ``pos``: the run's initial agent
    positions ``(n, d)``; ``side``: the initial box side; ``target``: the target
    position ``(d,)`` of the scenario geometry (whether or not a target element exists).
    """

    rng: np.random.Generator
    pos: np.ndarray
    cfg: ScenarioConfig
    dim: int
    side: float
    target: np.ndarray


@dataclass(frozen=True)
class WorldElement:
    """One kind of object in a scenario's world beyond the agents.

    Subclasses set :attr:`name` and :attr:`field` (the :class:`FlockState` field the
    element fills) and override the hooks they need; the defaults add nothing.
    """

    name: ClassVar[str] = ""
    field: ClassVar[str] = ""
    """``obstacles`` ``(B, M, 6)``, ``pred_pos`` ``(B, P, d)`` or ``target`` ``(B, d)``."""
    slot_blocks: ClassVar[tuple[str, ...]] = ()
    """Per-agent feature blocks (``d`` values each), gathered for every neighbour slot."""
    flock_blocks: ClassVar[tuple[str, ...]] = ()
    """Feature blocks common to the flock (``d`` values each), after the slots."""
    table: ClassVar[str] = ""
    """The evaluation table this element's scenarios use (``obstacles``, ``predator``)."""
    hazard: ClassVar[str] = ""
    """Feature block (``s0.o``, ``pred.p``) whose offset from the agent is its distance to
    this element's hazard; training's hazard weighting reads it (empty: no hazard)."""
    token_block: ClassVar[str] = ""
    """Name of the set model's tokens of this element (``o``: obstacle parts, ``pr``: the
    predator), read by :meth:`token_points`; empty: none."""
    token_count: ClassVar[int] = 0
    """Tokens of this element in a set model's layout (its nearest parts in view)."""

    def check(self, cfg: RunConfig, dim: int) -> None:
        """Raise :class:`ConfigError` when the run config does not fit this element."""

    def sample(self, layout: Layout) -> np.ndarray:
        """This element's part of one run's initial state (NumPy; shape of one run)."""
        raise NotImplementedError

    def stack(self, runs: list[np.ndarray]) -> np.ndarray:
        """The per-run arrays of :meth:`sample` as one batch (pads where sizes differ)."""
        return np.stack(runs)

    def slot_features(self, state: FlockState) -> tuple[tuple[Array, bool], ...]:
        """One ``(B, n, d)`` array per :attr:`slot_blocks` and whether it is a position."""
        return ()

    def flock_features(self, state: FlockState) -> tuple[tuple[Array, bool], ...]:
        """One ``(B, 1, d)`` array per :attr:`flock_blocks` and whether it is a position."""
        return ()

    def metric_inputs(self, traj: Trajectory) -> dict[str, np.ndarray]:
        """Keyword arguments of :func:`neuroflock.spatial.metrics.compute_metrics` it adds."""
        return {}

    def token_points(self, state: FlockState) -> tuple[Array, Array, Array] | None:
        """What a set model senses of this element as tokens of its own type (issue #27):
        ``(dist (B, n, M), point (B, n, M, d), vel (B, M, d))``, every agent's distance to
        each of the element's M parts (a part farther than the sensing radius is out of
        view), the closest point of it and the part's velocity; None: no tokens."""
        return None


_EMPTY: dict[str, Callable[[int, int], np.ndarray]] = {
    "obstacles": lambda runs, dim: np.zeros((runs, 0, 6)),
    "pred_pos": lambda runs, dim: np.zeros((runs, 0, dim)),
    "target": lambda runs, dim: np.zeros((runs, dim)),
}


@dataclass(frozen=True)
class Scenario:
    """Static description of a scenario (hashable: usable as a jit static argument)."""

    name: str
    dim: int
    terms: tuple[str, ...]
    """Names of the registered cost terms whose sum is the objective (paper Eq. 10)."""
    elements: tuple[WorldElement, ...] = ()
    """World objects beyond the agents, in the order they draw from the world stream."""
    description: str = ""
    table: str = ""
    """Evaluation table layout; empty: the first element's, else ``flocking``."""
    metrics: Callable[[Trajectory, ScenarioConfig], dict[str, float]] | None = None
    """The scenario's own metrics of a trajectory batch (NumPy, outside jit), by name:
    reported beside the built-in ones in ``metrics.json`` and the evaluation CSV."""

    def element(self, name: str) -> WorldElement | None:
        """The element called ``name``, or None."""
        return next((e for e in self.elements if e.name == name), None)

    @property
    def has_obstacles(self) -> bool:
        return self.element("obstacles") is not None

    @property
    def has_predator(self) -> bool:
        return self.element("predator") is not None

    @property
    def has_target(self) -> bool:
        return self.element("target") is not None

    @property
    def table_kind(self) -> str:
        """Which evaluation table reports this scenario (``flocking`` by default)."""
        if self.table:
            return self.table
        return next((e.table for e in self.elements if e.table), "flocking")


_REGISTRY: dict[str, Scenario] = {}
_LOADED: dict[str, str] = {}
"""``scenario.module`` value -> name under which it was imported (each loads once)."""


def register_scenario(scenario: Scenario) -> Scenario:
    """Add ``scenario`` to the registry (names are unique; the same object twice is a no-op)."""
    if not isinstance(scenario, Scenario):
        raise ConfigError(f"register_scenario takes a Scenario, got {type(scenario).__name__}")
    old = _REGISTRY.get(scenario.name)
    if old is not None and old != scenario:
        raise ConfigError(f"scenario {scenario.name!r} registered twice")
    if scenario.dim not in (2, 3):
        raise ConfigError(f"scenario {scenario.name!r}: dim must be 2 or 3, got {scenario.dim}")
    if not scenario.terms:
        raise ConfigError(f"scenario {scenario.name!r} has no cost terms")
    _REGISTRY[scenario.name] = scenario
    return scenario


def load_scenario_module(spec: str) -> None:
    """Import the user's scenario module ``spec`` once: a ``.py`` file or a module path.

    The module registers its scenarios (and cost terms) when imported. This runs the
    user's own code, named by the user in a config or on the command line; nothing
    read from a data or model file is ever imported.
    """
    if not spec or spec in _LOADED:
        return
    if spec.endswith(".py") or "/" in spec:
        path = Path(spec).expanduser().resolve()
        if not path.is_file():
            raise ConfigError(f"scenario module {spec!r}: no such file")
        digest = hashlib.sha256(str(path).encode()).hexdigest()[:12]
        name = f"neuroflock_user_scenario_{path.stem}_{digest}"
        module_spec = importlib.util.spec_from_file_location(name, path)
        if module_spec is None or module_spec.loader is None:
            raise ConfigError(f"scenario module {spec!r} cannot be imported")
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module
        try:
            module_spec.loader.exec_module(module)
        except ConfigError:
            del sys.modules[name]
            raise
        except Exception as exc:
            del sys.modules[name]
            raise ConfigError(
                f"scenario module {spec!r} failed: {type(exc).__name__}: {exc}"
            ) from exc
    else:
        name = spec
        try:
            importlib.import_module(spec)
        except ImportError as exc:
            raise ConfigError(f"scenario module {spec!r} cannot be imported: {exc}") from exc
    _LOADED[spec] = name


def get_scenario(name: str, module: str = "") -> Scenario:
    """The registered scenario ``name``; if there is none yet, ``module`` is imported first.

    Raises :class:`ConfigError` listing the known names otherwise.
    """
    if name not in _REGISTRY:
        load_scenario_module(module)
    try:
        return _REGISTRY[name]
    except KeyError:
        hint = "" if module else "; a scenario of your own: --scenario-module FILE.py"
        raise ConfigError(
            f"unknown scenario {name!r} (known: {', '.join(sorted(_REGISTRY))}){hint}"
        ) from None


def scenario_of(cfg: RunConfig) -> Scenario:
    """The scenario a run config names (loading its ``scenario.module`` first)."""
    return get_scenario(cfg.scenario.name, cfg.scenario.module)


def scenario_names() -> list[str]:
    return sorted(_REGISTRY)


def target_position(distance: float, dim: int) -> np.ndarray:
    """The target ``(dim,)``: ``distance`` from the origin along the drift (1, ..., 1)."""
    return np.full(dim, distance / np.sqrt(dim))


def initial_state(
    cfg: RunConfig, runs: int | None = None, first_run: int | None = None
) -> FlockState:
    """Seeded initial states of ``runs`` flocks, runs ``first_run ..``, as one batch.

    Agents' positions and velocities come from ``rng([seed, run])`` and do not depend
    on the scenario, so every scenario (and controller) of a seed starts from the
    same agents; the world elements draw from a second stream ``rng([seed, run, 1])``.
    Float32 arrays, see :class:`FlockState` for shapes.
    """
    scen = scenario_of(cfg)
    s, p = cfg.scenario, cfg.plant
    runs = cfg.runs if runs is None else runs
    first_run = cfg.first_run if first_run is None else first_run
    dim, n = scen.dim, s.agents
    for element in scen.elements:
        element.check(cfg, dim)
    spacing = safe_distance(s.dmin, p.amax, s.vel_low, s.vel_high, dim)
    side = s.box_side()
    target = target_position(s.target_distance, dim)
    pos, vel = [], []
    parts: dict[str, list[np.ndarray]] = {e.name: [] for e in scen.elements}
    for run in range(first_run, first_run + runs):
        rng = run_rng(cfg.seed, run)
        pos.append(sample_positions(rng, n, dim, side, spacing))
        vel.append(sample_velocities(rng, n, dim, s.vel_low, s.vel_high))
        layout = Layout(
            rng=np.random.default_rng([int(cfg.seed), int(run), 1]),
            pos=pos[-1],
            cfg=s,
            dim=dim,
            side=side,
            target=target,
        )
        for element in scen.elements:
            parts[element.name].append(element.sample(layout))
    world = {field: empty(runs, dim) for field, empty in _EMPTY.items()}
    for element in scen.elements:
        world[element.field] = element.stack(parts[element.name])
    f32: Callable[[Any], jnp.ndarray] = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
    pred_pos = world["pred_pos"]
    return FlockState(
        pos=f32(np.stack(pos)),
        vel=f32(np.stack(vel)),
        pred_pos=f32(pred_pos),
        pred_vel=f32(np.zeros_like(pred_pos)),
        pred_acc=f32(np.zeros_like(pred_pos)),
        obstacles=f32(world["obstacles"]),
        target=f32(world["target"]),
    )


def world_metric_inputs(scenario: Scenario, traj: Trajectory) -> dict[str, np.ndarray]:
    """The metric inputs of every element of ``scenario`` (:meth:`WorldElement.metric_inputs`)."""
    out: dict[str, np.ndarray] = {}
    for element in scenario.elements:
        out.update(element.metric_inputs(traj))
    return out
