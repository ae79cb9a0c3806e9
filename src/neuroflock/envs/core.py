"""The functional environment: ``reset(key)`` and ``step(key, state, actions)``, one flock.

In the style of gymnax and JaxMARL: an :class:`FlockEnv` holds only static settings
and constants; its two methods are pure functions of their arguments, jittable and
``vmap``-able over flocks (``jax.vmap(env.step)`` steps B flocks at once).

- ``reset(key) -> (obs, state)``: the key picks one of the env's ``pool`` initial states,
  drawn beforehand by the scenario's own sampler (:func:`neuroflock.scenarios.initial_state`,
  runs ``0 .. pool-1`` of the config's seed: NumPy, so outside jit), so a reset is an
  index into constants; :meth:`FlockEnv.reset_run` starts from a chosen run.
- ``step(key, state, actions) -> (obs, state, reward, terminated, truncated, info)``:
  ``actions`` ``(n, d)`` are accelerations, bounded in norm by ``amax`` as the runner
  bounds every controller's command; the safety filter and the perturbation model, when
  the config asks for them, act as they do on a controller
  (:mod:`neuroflock.controllers.safety`, :mod:`neuroflock.controllers.perturb`); the
  plant and the predator advance one control step (:func:`neuroflock.simulation.world_step`).
  The transition is deterministic given the state (the perturbations draw from per-run
  streams in the state, seeded as the runner seeds run r): ``key`` is accepted for the
  API and unused.

Observations ``(n, F)`` are the DNC's features (``encoding`` ``relative`` or
``absolute``, :func:`neuroflock.learning.features.encode`) or the set model's tokens
(``tokens``), of the state the agents observe (perturbed, if so configured). Rewards
``(n,)``: :mod:`neuroflock.envs.rewards`. ``terminated``: the state went non-finite, or
an event named in ``terminate_on`` happened; ``truncated``: the run's ``control_steps``
are done.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from neuroflock.api import check_config
from neuroflock.controllers.mpc import make_dmpc
from neuroflock.controllers.perturb import Disturbed, Perturbed, wrap_command, wrap_observation
from neuroflock.controllers.safety import SafetyFiltered, wrap
from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState, bound_norm
from neuroflock.envs import rewards
from neuroflock.envs.options import EnvOptions
from neuroflock.learning.features import encode
from neuroflock.plants import make_plant
from neuroflock.scenarios import initial_state, scenario_of
from neuroflock.simulation import make_dynamics, world_step


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class EnvState:
    """One flock's environment state (a pytree; ``vmap`` adds a leading flock axis).

    ``world``: the :class:`FlockState` without its batch axis (``pos`` ``(n, d)``, ...);
    ``obs_carry`` / ``cmd_carry``: the perturbation model's and the safety filter's
    carries (batch axis of one); ``t``: control steps done (int32); ``run``: the index
    of the initial state in the pool (int32; it also seeds the perturbations).
    """

    world: FlockState
    obs_carry: Any
    cmd_carry: Any
    t: Array
    run: Array


@dataclass(frozen=True)
class Commanded:
    """A controller whose command is its params: the agents' actions ``(B, n, d)``.

    The safety filter and the command perturbations wrap it as they wrap any controller.
    """

    name: str = "env"

    def init(self, params: Any, state: FlockState) -> tuple:
        return ()

    def step(self, params: Any, state: FlockState, carry: tuple) -> tuple[Array, tuple]:
        return params, carry


@dataclass(frozen=True)
class Observer:
    """A controller whose "command" is the observation ``(B, n, F)``: the perturbation
    model wraps it as it wraps a DNC (local views, delay), so observations are what a
    distributed controller would sense."""

    scenario: Any
    encoding: str
    neighbors: int
    radius: float
    rows: int = 0
    """Only the first ``rows`` agents of each (view) flock (0: all); set by the wrapper."""
    name: str = "env"

    def init(self, params: Any, state: FlockState) -> tuple:
        return ()

    def step(self, params: Any, state: FlockState, carry: tuple) -> tuple[Array, tuple]:
        obs = encode(state, self.scenario, self.encoding, self.neighbors, self.radius)
        return (obs[:, : self.rows] if self.rows else obs), carry


def _batch(x: Any) -> Any:
    return jax.tree.map(lambda a: a[None], x)


def _unbatch(x: Any) -> Any:
    return jax.tree.map(lambda a: a[0], x)


def _with_run(ctrl: Any, params: Any, inner: Any, run: Array) -> Any:
    """``params`` of a wrapped controller with the innermost params ``inner`` and the
    perturbation streams of run ``run`` (the wrappers' ``first_run``)."""
    if isinstance(ctrl, Disturbed | Perturbed):
        first = jnp.asarray(run, jnp.uint32)
        return (_with_run(ctrl.inner, params[0], inner, run), params[1], first, params[3])
    if isinstance(ctrl, SafetyFiltered):
        return _with_run(ctrl.inner, params, inner, run)
    return inner


class FlockEnv:
    """A scenario as a functional environment (module docstring). Build with
    :func:`neuroflock.envs.make_env`; the attributes are static.

    Attributes:
      config: the run config (scenario, plant, safety, perturb, time, seed).
      options: the :class:`~neuroflock.envs.options.EnvOptions`.
      scenario, plant: the scenario and the plant flying the agents.
      agents, dim, obs_size: n, d and F; ``control_steps``: K, the run length.
    """

    def __init__(self, config: RunConfig, options: EnvOptions) -> None:
        cfg = check_config(config)
        self.config, self.options = cfg, options
        if cfg.perturb.predict != "none" or cfg.perturb.observer > 0:
            # The observer here encodes features; the commands are the caller's actions.
            raise ConfigError(
                "perturb.predict and perturb.observer are not available in the environments yet"
            )
        self.scenario = scen = scenario_of(cfg)
        self.plant = make_plant(cfg.plant, scen.dim)
        self.dyn = make_dynamics(self.plant, scen, cfg.scenario.predator_factor)
        self.agents, self.dim = cfg.scenario.agents, scen.dim
        self.control_steps = cfg.control_steps
        self.amax = float(cfg.plant.amax)
        # The rewards are DMPC's per-agent objective over the neighbourhood the options ask.
        reward_cfg = dataclasses.replace(
            cfg, dmpc=dataclasses.replace(cfg.dmpc, sensing_radius=options.reward_radius)
        )
        self.dmpc, _ = make_dmpc(reward_cfg, scen)
        observer = Observer(scen, options.encoding, options.neighbors_for(cfg), options.radius)
        # The perturbation model reads the controller's name to pick local views
        # (distributed controllers) over broadcasts: the agents here are distributed.
        local = dataclasses.replace(cfg, controller="dnc")
        self.observer, self.obs_params = wrap_observation(observer, (), local)
        self.commander, self.cmd_params = wrap_command(wrap(Commanded(), cfg, scen), (), cfg)
        pool = initial_state(cfg, runs=options.pool, first_run=0)
        if isinstance(pool.plant, tuple) and not pool.plant:
            pool = pool.replace(plant=self.plant.init(pool.pos, pool.vel))
        self.pool = pool
        # The observation's shape without running (or compiling) anything.
        obs, _ = jax.eval_shape(self.reset_run, jnp.asarray(0, jnp.int32))
        self.obs_size = int(obs.shape[-1])

    def __repr__(self) -> str:
        s = self.config.scenario
        return f"FlockEnv({s.name!r}, agents={s.agents}, control_steps={self.control_steps})"

    def _observe(
        self, world: FlockState, carry: Any, run: Array, idx: Array | None = None
    ) -> tuple[Array, Any]:
        """One flock's observation ``(n, F)``; ``idx (1, n, S)``: the rewards' kNN slots,
        which unperturbed slot features of at most S neighbours reuse (one kNN a step)."""
        o = self.observer
        plain = isinstance(o, Observer) and o.encoding != "tokens"
        if plain and idx is not None and idx.shape[-1] >= o.neighbors:
            obs = encode(world, o.scenario, o.encoding, o.neighbors, o.radius, idx)
            return obs[0], carry
        params = _with_run(o, self.obs_params, (), run)
        obs, carry = o.step(params, world, carry)
        return obs[0], carry

    def reset_run(self, run: Array) -> tuple[Array, EnvState]:
        """Start from initial state ``run`` of the pool (int32 scalar, traced or not)."""
        run = jnp.asarray(run, jnp.int32)
        world = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, run, 0), self.pool)
        zero = jnp.zeros_like(world.pos)
        obs_carry = self.observer.init(_with_run(self.observer, self.obs_params, (), run), world)
        cmd_carry = self.commander.init(
            _with_run(self.commander, self.cmd_params, zero, run), world
        )
        obs, obs_carry = self._observe(world, obs_carry, run)
        state = EnvState(_unbatch(world), obs_carry, cmd_carry, jnp.zeros((), jnp.int32), run)
        return obs, state

    def reset(self, key: Array) -> tuple[Array, EnvState]:
        """``(obs (n, F), state)`` of an initial state drawn by ``key`` from the pool."""
        run = jax.random.randint(key, (), 0, self.options.pool, dtype=jnp.int32)
        return self.reset_run(run)

    def step(
        self, key: Array, state: EnvState, actions: Array
    ) -> tuple[Array, EnvState, Array, Array, Array, dict[str, Array]]:
        """One control step under ``actions (n, d)`` (accelerations; bounded by amax).

        Returns ``(obs (n, F), state, reward (n,), terminated, truncated, info)``; info
        holds the flock's metrics after the step (scalars: ``diameter``, ``vc``,
        ``collisions`` (agents in collision), ``min_distance``, ``cost`` (the mean
        objective), ``t`` (time), and the obstacle and predator ones where they apply).
        """
        del key  # deterministic given the state (module docstring)
        world = _batch(state.world)
        act = bound_norm(jnp.asarray(actions, world.pos.dtype)[None], self.amax)
        params = _with_run(self.commander, self.cmd_params, act, state.run)
        acc, cmd_carry = self.commander.step(params, world, state.cmd_carry)
        extra = (
            self.commander.disturbance(cmd_carry) if isinstance(self.commander, Disturbed) else None
        )
        new, _ = world_step(self.dyn, world, acc, extra)
        acc = bound_norm(acc, self.amax)
        s = self.config.scenario
        reward, cost, ev, idx = rewards.agent_rewards(self.dmpc, new, acc, self.options.penalties)
        obs, obs_carry = self._observe(new, state.obs_carry, state.run, idx)
        t = state.t + 1
        finite = jnp.isfinite(new.pos).all() & jnp.isfinite(new.vel).all()
        centroid = jnp.mean(new.pos, axis=1)
        reached = jnp.sum((centroid - new.target) ** 2, axis=-1) <= s.target_radius**2
        happened = {
            "collision": ev["collision"].any(),
            "obstacle": ev["obstacle"].any(),
            "predator": ev["predator"].any(),
            "target": reached[0] & self.scenario.has_target,
        }
        terminated = ~finite
        for name in self.options.terminate_on:
            terminated = terminated | happened[name]
        truncated = (t >= self.control_steps) & ~terminated
        info = {
            **{k: v[0] for k, v in rewards.flock_metrics(new).items()},
            "collisions": jnp.sum(ev["collision"][0]),
            "min_distance": ev["min_distance"][0],
            "cost": jnp.mean(cost[0]),
            "t": t.astype(new.pos.dtype) * float(self.config.plant.control_dt),
        }
        if self.scenario.has_obstacles:
            info["obstacle_collisions"] = jnp.sum(ev["obstacle"][0])
            info["min_obstacle_distance"] = ev["min_obstacle_distance"][0]
        if self.scenario.has_predator:
            info["predator_collisions"] = jnp.sum(ev["predator"][0])
            info["min_predator_distance"] = ev["min_predator_distance"][0]
        if self.scenario.has_target:
            info["target_reached"] = happened["target"]
        new_state = EnvState(_unbatch(new), obs_carry, cmd_carry, t, state.run)
        return obs, new_state, reward[0], terminated, truncated, info
