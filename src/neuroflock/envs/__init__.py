"""The paper's scenarios as reinforcement-learning environments (docs/environments.md).

Three interfaces over one set of jitted functions:

- :func:`make_env` builds a functional, batched JAX environment
  (:class:`~neuroflock.envs.core.FlockEnv`, gymnax/JaxMARL style):
  ``obs, state = env.reset(key)``, ``obs, state, reward, terminated, truncated, info =
  env.step(key, state, actions)``, pure and ``vmap``-able over flocks;
- :class:`~neuroflock.envs.parallel.FlockParallelEnv`: a PettingZoo ``ParallelEnv``, one
  agent per flock member (needs the ``envs`` extra);
- :class:`~neuroflock.envs.gym.FlockGymEnv`: a Gymnasium ``Env``, the whole flock as one
  agent (``envs`` extra), registered on import as ``neuroflock/Basic-v0``,
  ``neuroflock/Collision-v0``, ``neuroflock/Obstacles-v0``, ``neuroflock/Predator-v0``,
  ``neuroflock/Basic3D-v0`` and ``neuroflock/Collision3D-v0``.
"""

from __future__ import annotations

import importlib.util
from typing import Any

from neuroflock.envs.core import EnvState, FlockEnv
from neuroflock.envs.options import EnvOptions, parse_options
from neuroflock.envs.rewards import EVENTS

ENV_IDS: dict[str, str] = {
    "neuroflock/Basic-v0": "basic",
    "neuroflock/Collision-v0": "collision",
    "neuroflock/Obstacles-v0": "obstacles",
    "neuroflock/Predator-v0": "predator",
    "neuroflock/Basic3D-v0": "basic3d",
    "neuroflock/Collision3D-v0": "collision3d",
}
"""Gymnasium ids of the built-in scenarios (a scenario of one's own: ``make_env``)."""

_CACHE: dict[Any, FlockEnv] = {}


def _key(name: str, options: dict[str, Any]) -> Any:
    def freeze(v: Any) -> Any:
        if isinstance(v, dict):
            return tuple(sorted((k, freeze(x)) for k, x in v.items()))
        if isinstance(v, list | tuple):
            return tuple(freeze(x) for x in v)
        return v

    return (name, freeze(options))


def make_env(name: str, **options: Any) -> FlockEnv:
    """The functional environment of scenario ``name`` (registered, or ``module``'s).

    Options (all keywords; :mod:`neuroflock.envs.options`): ``agents``, ``time``,
    ``seed``, ``module`` (a scenario file of one's own), ``safety`` (``none``/``cbf``),
    ``perturb`` (a dict of ``[perturb]`` keys), ``overrides`` (dotted config keys),
    ``config`` (a :class:`~neuroflock.core.config.RunConfig` to start from), and the
    :class:`EnvOptions` fields (``encoding``, ``neighbors``, ``radius``, the three
    penalties, ``terminate_on``, ``pool``). Equal arguments return the same object, so
    its jitted functions are shared. Raises ConfigError for a bad option.
    """
    try:
        key = _key(name, options)
        hash(key)
    except TypeError:
        key = None
    if key is not None and key in _CACHE:
        return _CACHE[key]
    cfg, opts = parse_options(name, options)
    env = FlockEnv(cfg, opts)
    if key is not None:
        _CACHE[key] = env
    return env


def _register_gymnasium() -> None:
    """Register :data:`ENV_IDS` with Gymnasium when it is installed (the ``envs`` extra)."""
    if importlib.util.find_spec("gymnasium") is None:
        return
    import gymnasium  # optional dependency: deferred (tests/test_layers.py allows it)

    for env_id, scenario in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="neuroflock.envs.gym:FlockGymEnv",
                kwargs={"scenario": scenario},
                disable_env_checker=True,
            )


_register_gymnasium()

__all__ = ["ENV_IDS", "EVENTS", "EnvOptions", "EnvState", "FlockEnv", "make_env"]
