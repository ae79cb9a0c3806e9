"""What the Gymnasium and PettingZoo wrappers share: one flock of a :class:`FlockEnv`
stepped through its jitted functions on the host, seeding, and the rendering.

Seeding: ``reset(seed=s)`` starts from ``env.reset(jax.random.PRNGKey(s))``, so the same
seed gives the same trajectory through every interface; a reset without a seed draws
the next key from a NumPy generator seeded by the last seed (or fresh entropy).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.core.trajectory import Trajectory
from neuroflock.envs.core import EnvState, FlockEnv
from neuroflock.viz.animate import frame_rgb

TRAIL = 15
"""Control steps of trail behind each agent in a rendered frame (as the animations)."""
_STEP_KEY = jax.random.PRNGKey(0)  # the step's key is unused (FlockEnv.step)


def jitted(env: FlockEnv) -> tuple[Any, Any]:
    """``(jit(env.reset), jit(env.step))``, compiled once per environment object."""
    fns = getattr(env, "_jitted", None)
    if fns is None:
        fns = (jax.jit(env.reset), jax.jit(env.step))
        env._jitted = fns  # type: ignore[attr-defined]
    return fns


class Host:
    """One flock of ``env`` on the host (NumPy in, NumPy out)."""

    def __init__(self, env: FlockEnv) -> None:
        self.env = env
        self._reset, self._step = jitted(env)
        self.state: EnvState | None = None
        self.rng = np.random.default_rng()
        self.history: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=TRAIL + 1)

    def reset(self, seed: int | None) -> np.ndarray:
        """Observation ``(n, F)`` float32 of a new episode (module docstring for ``seed``)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            key = jax.random.PRNGKey(seed)
        else:
            key = jax.random.PRNGKey(int(self.rng.integers(0, 2**31 - 1)))
        obs, self.state = self._reset(key)
        self.history.clear()
        self._remember()
        return np.asarray(obs, np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool, dict]:
        """``(obs (n, F), rewards (n,), terminated, truncated, info)`` of one control step."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        act = jnp.asarray(np.asarray(actions, np.float32).reshape(self.env.agents, self.env.dim))
        obs, self.state, reward, term, trunc, info = self._step(_STEP_KEY, self.state, act)
        self._remember()
        host = {k: v.item() for k, v in jax.device_get(info).items()}
        return (
            np.asarray(obs, np.float32),
            np.asarray(reward, np.float32),
            bool(term),
            bool(trunc),
            host,
        )

    def _remember(self) -> None:
        w = jax.device_get(self.state.world)
        self.history.append((np.asarray(w.pos), np.asarray(w.vel), np.asarray(w.pred_pos)))

    def render(self) -> np.ndarray:
        """The current state with its trail, drawn as the animations draw it: ``(H, W, 3)``."""
        if self.state is None:
            raise RuntimeError("call reset() before render()")
        pos, vel, pred = (np.stack([h[i] for h in self.history])[None] for i in range(3))
        w = jax.device_get(self.state.world)
        k = pos.shape[1] - 1
        traj = Trajectory(
            pos=pos,
            vel=vel,
            acc=np.zeros((1, k, *pos.shape[2:]), np.float32),
            pred_pos=pred,
            pred_vel=np.zeros_like(pred),
            obstacles=np.asarray(w.obstacles)[None],
            target=np.asarray(w.target)[None],
            dt=float(self.env.config.plant.control_dt),
            eta=1,
        )
        title = self.env.scenario.name
        return frame_rgb(traj, 0, has_target=self.env.scenario.has_target, title=title)
