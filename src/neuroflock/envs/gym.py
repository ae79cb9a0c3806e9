"""The Gymnasium environment: the whole flock as one agent (centralised learners).

``gymnasium.make("neuroflock/Obstacles-v0", agents=10)`` (after ``import
neuroflock.envs``) or ``FlockGymEnv("obstacles", agents=10)``; the keywords are
:func:`neuroflock.envs.make_env`'s. Observation: every agent's ``(n, F)`` features
(float32, unbounded); action: every agent's acceleration ``(n, d)`` in
``[-amax, amax]`` per component (the norm is bounded to amax, as the plant bounds it);
reward: the mean of the agents' rewards (``info["rewards"]`` holds them all). Needs the
``envs`` extra (``pip install neuroflock[envs]``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from neuroflock.envs import make_env
from neuroflock.envs.host import Host


class FlockGymEnv(gymnasium.Env):
    """A scenario as a Gymnasium ``Env`` (module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenario: str = "basic", render_mode: str | None = None, **options: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = make_env(scenario, **options)
        self.host = Host(self.env)
        self.render_mode = render_mode
        n, d, f = self.env.agents, self.env.dim, self.env.obs_size
        self.observation_space = spaces.Box(-np.inf, np.inf, (n, f), np.float32)
        self.action_space = spaces.Box(-self.env.amax, self.env.amax, (n, d), np.float32)
        self.metadata = {**self.metadata, "render_fps": round(1 / self.env.config.plant.control_dt)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        return self.host.reset(seed), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, rewards, term, trunc, info = self.host.step(action)
        return obs, float(rewards.mean()), term, trunc, {**info, "rewards": rewards}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.host.render()
