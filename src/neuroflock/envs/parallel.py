"""The PettingZoo environment: one agent per flock member (``ParallelEnv``).

``FlockParallelEnv("predator", agents=10)``; the keywords are
:func:`neuroflock.envs.make_env`'s. Agents ``agent_0 .. agent_{n-1}``; each observes its
own ``(F,)`` features, acts with its own acceleration ``(d,)`` in ``[-amax, amax]`` per
component (norm bounded to amax) and gets its own reward (:mod:`neuroflock.envs.rewards`);
an agent without an action this step gets zero acceleration. Every agent ends together
(the flock's episode ends), and each agent's info holds the flock's metrics. Needs the
``envs`` extra.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from neuroflock.envs import make_env
from neuroflock.envs.host import Host


class FlockParallelEnv(ParallelEnv):
    """A scenario as a PettingZoo ``ParallelEnv`` (module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "neuroflock_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(self, scenario: str = "basic", render_mode: str | None = None, **options: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = make_env(scenario, **options)
        self.host = Host(self.env)
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(self.env.agents)]
        self.agents: list[str] = []
        self._obs = spaces.Box(-np.inf, np.inf, (self.env.obs_size,), np.float32)
        self._act = spaces.Box(-self.env.amax, self.env.amax, (self.env.dim,), np.float32)
        self._seed: int | None = None

    @functools.cache  # noqa: B019 (one space object per agent, as PettingZoo asks)
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return self._act

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        obs = self.host.reset(seed)
        self.agents = list(self.possible_agents)
        return dict(zip(self.agents, obs, strict=True)), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        act = np.zeros((self.env.agents, self.env.dim), np.float32)
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                act[i] = actions[a]
        obs, rewards, term, trunc, info = self.host.step(act)
        agents = self.agents
        out = (
            dict(zip(agents, obs, strict=True)),
            {a: float(r) for a, r in zip(agents, rewards, strict=True)},
            dict.fromkeys(agents, term),
            dict.fromkeys(agents, trunc),
            {a: dict(info) for a in agents},
        )
        if term or trunc:
            self.agents = []
        return out

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.host.render()

    def close(self) -> None:
        pass
