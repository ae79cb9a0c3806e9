"""The environments' options: what :func:`neuroflock.envs.make_env` accepts, checked once.

Two kinds of option: the environment's own (:class:`EnvOptions`: observation encoding,
penalties, termination, pool size) and the run config's (scenario size, plant, safety
filter, perturbations, run length, seed), given as keywords (``agents``, ``time``,
``seed``, ``module``, ``safety``, ``perturb``) or as dotted config keys in
``overrides`` (``{"scenario.obstacles": 10, "plant.amax": 2.0}``). Every bad value is a
:class:`~neuroflock.core.errors.ConfigError` with a one-line message, raised before
anything is built.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from neuroflock.core.config import RunConfig, override
from neuroflock.core.errors import ConfigError
from neuroflock.envs.rewards import EVENTS, Penalties
from neuroflock.learning.features import DEFAULT_NEIGHBORS, ENCODINGS
from neuroflock.learning.tokens import DEFAULT_RADIUS, DEFAULT_TOKENS

MAX_POOL = 100_000
"""Most initial states an environment draws beforehand (NumPy, at construction)."""


@dataclass(frozen=True)
class EnvOptions:
    """The environment's own settings (hashable)."""

    encoding: str = "relative"
    """Observation: ``relative`` or ``absolute`` (the DNC's features), ``tokens`` (the set
    model's)."""
    neighbors: int = 0
    """Neighbour slots N of the features (0: 5), or the token cap K (0: 16); at most n - 1."""
    radius: float = DEFAULT_RADIUS
    """Sensing radius of the tokens [length]."""
    collision_penalty: float = 10.0
    obstacle_penalty: float = 10.0
    predator_penalty: float = 10.0
    """Reward subtracted from an agent per step it ends in that event (>= 0)."""
    terminate_on: tuple[str, ...] = ()
    """Events that end an episode (``collision``, ``obstacle``, ``predator``, ``target``);
    a non-finite state always does."""
    pool: int = 64
    """Initial states drawn beforehand (runs 0 .. pool-1 of the config's seed)."""
    reward_radius: float = 0.0
    """The rewards' neighbourhood: each agent's ``dmpc.neighbors`` nearest (0: paper Eq. 8,
    the default), or also every agent within this radius [length] (the project's DMPC
    flies with 10, in up to ``dmpc.max_neighbors`` slots: a kNN of 24 that costs 4x the
    rest of a step at 30 agents)."""

    @property
    def penalties(self) -> Penalties:
        return Penalties(self.collision_penalty, self.obstacle_penalty, self.predator_penalty)

    def neighbors_for(self, cfg: RunConfig) -> int:
        """N (or K) for ``cfg``'s flock size."""
        if self.neighbors:
            return self.neighbors
        default = DEFAULT_TOKENS if self.encoding == "tokens" else DEFAULT_NEIGHBORS
        return min(default, cfg.scenario.agents - 1)


_RUN_KEYS = ("agents", "time", "seed", "module", "safety", "perturb", "overrides", "config")


def _check_env_options(o: EnvOptions, cfg: RunConfig) -> None:
    if o.encoding not in ENCODINGS:
        raise ConfigError(f"encoding must be one of {', '.join(ENCODINGS)}, got {o.encoding!r}")
    n = cfg.scenario.agents
    if isinstance(o.neighbors, bool) or not isinstance(o.neighbors, int) or o.neighbors < 0:
        raise ConfigError(f"neighbors must be a non-negative integer, got {o.neighbors!r}")
    slot = o.encoding != "tokens"
    if slot and o.neighbors > n - 1:
        raise ConfigError(f"neighbors must be at most agents - 1 = {n - 1}, got {o.neighbors}")
    q = cfg.perturb
    sensing = q.pos_noise > 0 or q.vel_noise > 0 or q.dropout > 0
    if slot and sensing and o.neighbors_for(cfg) > min(q.view, n - 1):
        raise ConfigError(
            f"neighbors ({o.neighbors_for(cfg)}) must be at most perturb.view ({q.view}): "
            "an agent's features come from its local view"
        )
    for name in (
        "radius",
        "collision_penalty",
        "obstacle_penalty",
        "predator_penalty",
        "reward_radius",
    ):
        v = getattr(o, name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")
    bad = [e for e in o.terminate_on if e not in EVENTS]
    if bad:
        raise ConfigError(f"terminate_on: unknown event {bad[0]!r} (known: {', '.join(EVENTS)})")
    if isinstance(o.pool, bool) or not isinstance(o.pool, int) or not 1 <= o.pool <= MAX_POOL:
        raise ConfigError(f"pool must be an integer in [1, {MAX_POOL}], got {o.pool!r}")


def parse_options(name: str, options: dict[str, Any]) -> tuple[RunConfig, EnvOptions]:
    """The run config and env options of ``make_env(name, **options)`` (module docstring)."""
    known = {f.name for f in dataclasses.fields(EnvOptions)}
    unknown = sorted(set(options) - known - set(_RUN_KEYS))
    if unknown:
        names = ", ".join(sorted(known | set(_RUN_KEYS)))
        raise ConfigError(f"unknown environment option {unknown[0]!r} (known: {names})")
    cfg = options.get("config") or RunConfig()
    if not isinstance(cfg, RunConfig):
        raise ConfigError(f"config must be a RunConfig, got {type(cfg).__name__}")
    dotted: dict[str, Any] = {"scenario.name": name}
    for key, path in (("agents", "scenario.agents"), ("time", "time"), ("seed", "seed")):
        if key in options:
            dotted[path] = options[key]
    if "module" in options:
        dotted["scenario.module"] = options["module"]
    if "safety" in options:
        dotted["safety.filter"] = options["safety"]
    perturb = options.get("perturb") or {}
    if not isinstance(perturb, dict):
        raise ConfigError(f"perturb must be a dict of [perturb] keys, got {perturb!r}")
    dotted.update({f"perturb.{k}": v for k, v in perturb.items()})
    extra = options.get("overrides") or {}
    if not isinstance(extra, dict):
        raise ConfigError(f"overrides must be a dict of dotted config keys, got {extra!r}")
    dotted.update(extra)
    cfg = override(cfg, dotted)
    env = {k: v for k, v in options.items() if k in known}
    if "terminate_on" in env:
        t = env["terminate_on"]
        env["terminate_on"] = (t,) if isinstance(t, str) else tuple(t)
    opts = EnvOptions(**env)
    _check_env_options(opts, cfg)
    return cfg, opts
