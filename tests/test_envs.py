"""The environments (neuroflock.envs): PettingZoo's and Gymnasium's own checkers on every
built-in scenario, one trajectory through all three interfaces for one seed, rewards equal
to the distributed MPC's own objective code on the same states, and the one-line errors.

The Gymnasium and PettingZoo parts need the ``envs`` extra: they skip without it, except
under CI=true. Small flocks, short runs; every environment is built once (``make_env``
returns the same object for the same options, so the compiled step is shared).
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import require
from neuroflock.core.errors import ConfigError
from neuroflock.core.geometry import signed_distance
from neuroflock.core.planar import planes
from neuroflock.core.state import bound_norm
from neuroflock.envs import ENV_IDS, make_env
from neuroflock.envs.host import jitted
from neuroflock.learning.features import encode

SCENARIOS = tuple(ENV_IDS.values())
SMALL = {"agents": 5, "time": 1.5, "pool": 4}  # 5 control steps
EXAMPLE = str(Path(__file__).resolve().parents[1] / "examples" / "spacing.py")


def actions_of(env, seed: int, steps: int) -> np.ndarray:
    """Seeded accelerations ``(steps, n, d)`` inside the plant's bound."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-env.amax, env.amax, (steps, env.agents, env.dim)).astype(np.float32)
    return a


def rollout(env, key, acts):
    """Observations, rewards and states of the jitted functional API."""
    reset, step = jitted(env)
    obs, state = reset(key)
    out = [(np.asarray(obs), None, state)]
    for a in acts:
        obs, state, r, _, _, _ = step(key, state, jnp.asarray(a))
        out.append((np.asarray(obs), np.asarray(r), state))
    return out


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_pettingzoo_parallel_api(scenario):
    require("pettingzoo")
    from pettingzoo.test import parallel_api_test

    from neuroflock.envs.parallel import FlockParallelEnv

    parallel_api_test(FlockParallelEnv(scenario, **SMALL), num_cycles=10)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_gymnasium_check_env(scenario):
    require("gymnasium")
    from gymnasium.utils.env_checker import check_env

    from neuroflock.envs.gym import FlockGymEnv

    render = scenario == "obstacles"  # one render check: drawing is the same code for all
    env = FlockGymEnv(scenario, render_mode="rgb_array" if render else None, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded observation boxes are intended
        check_env(env, skip_render_check=not render)
    if render:
        env.reset(seed=0)
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[-1] == 3
        assert frame.std() > 0


def test_gymnasium_make_by_id():
    gym = require("gymnasium")
    env = gym.make("neuroflock/Obstacles-v0", **SMALL)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    assert env.unwrapped.env.scenario.name == "obstacles"


def test_same_seed_same_trajectory_through_every_interface():
    require("gymnasium")
    require("pettingzoo")
    from neuroflock.envs.gym import FlockGymEnv
    from neuroflock.envs.parallel import FlockParallelEnv

    env = make_env("predator", **SMALL)
    acts = actions_of(env, 1, 4)
    ref = rollout(env, jax.random.PRNGKey(7), acts)
    again = rollout(env, jax.random.PRNGKey(7), acts)
    g, p = FlockGymEnv("predator", **SMALL), FlockParallelEnv("predator", **SMALL)
    g_obs, _ = g.reset(seed=7)
    p_obs, _ = p.reset(seed=7)
    np.testing.assert_array_equal(g_obs, ref[0][0])
    np.testing.assert_array_equal(np.stack([p_obs[a] for a in p.agents]), ref[0][0])
    for k, a in enumerate(acts, start=1):
        np.testing.assert_array_equal(again[k][0], ref[k][0])
        obs, reward, _, _, info = g.step(a)
        np.testing.assert_array_equal(obs, ref[k][0])
        np.testing.assert_array_equal(info["rewards"], ref[k][1])
        assert reward == pytest.approx(float(ref[k][1].mean()))
        agents = list(p.agents)
        obs, rew, *_ = p.step({name: a[i] for i, name in enumerate(agents)})
        np.testing.assert_array_equal(np.stack([obs[x] for x in agents]), ref[k][0])
        np.testing.assert_array_equal(np.array([rew[x] for x in agents]), ref[k][1])
    # Another seed starts elsewhere (the pool holds distinct initial states).
    other = [np.asarray(jitted(env)[0](jax.random.PRNGKey(s))[0]) for s in range(8)]
    assert len({o.tobytes() for o in other}) > 1


def test_vmap_over_flocks_is_each_flock_alone():
    env = make_env("obstacles", **SMALL)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    _, states = jax.jit(jax.vmap(env.reset))(keys)
    acts = jnp.asarray(actions_of(env, 2, 3))
    obs2, _, r, *_ = jax.jit(jax.vmap(env.step))(keys, states, acts)
    assert obs2.shape == (3, env.agents, env.obs_size) and r.shape == (3, env.agents)
    _, step = jitted(env)
    for b in range(3):
        one = jax.tree.map(lambda x, b=b: x[b], states)
        o, _, rb, *_ = step(keys[b], one, acts[b])
        np.testing.assert_allclose(np.asarray(o), np.asarray(obs2[b]), rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(np.asarray(rb), np.asarray(r[b]), rtol=1e-6, atol=1e-4)


def test_truncated_after_the_run_length():
    env = make_env("basic", **SMALL)
    assert env.control_steps == 5
    _, state = env.reset(jax.random.PRNGKey(0))
    _, step = jitted(env)
    flags = []
    for a in actions_of(env, 0, 5):
        _, state, _, term, trunc, _ = step(jax.random.PRNGKey(0), state, jnp.asarray(a))
        flags.append((bool(term), bool(trunc)))
    assert flags == [(False, False)] * 4 + [(False, True)]


@partial(jax.jit, static_argnums=0)
def _stage_of(ref, still):
    return ref._stage(tuple(p[None] for p in planes(still.pos)), ref.context(still))[0]


def _stage_reference(env, state, acc):
    """The distributed MPC's hand-derived stage cost (its ``_stage``, the path its solver
    runs) of every agent at ``state``, plus its effort on ``acc``, negated, minus the
    event penalties computed here with NumPy."""
    # Horizon 1 from a state at rest: DMPC's constant-velocity prediction of the
    # neighbours (and the predator) is then exactly where they are.
    ref = dataclasses.replace(env.dmpc, horizon=1, predator_model="constant_velocity")
    z = jnp.zeros_like
    still = state.replace(vel=z(state.vel), pred_vel=z(state.pred_vel), pred_acc=z(state.pred_acc))
    val = _stage_of(ref, still)
    effort = ref.cost_weights.lam * np.sum(np.asarray(acc) ** 2, axis=-1)
    pos = np.asarray(state.pos, np.float64)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    d[:, np.arange(pos.shape[1]), np.arange(pos.shape[1])] = np.inf
    s, o = env.config.scenario, env.options
    pen = o.collision_penalty * (d.min(axis=-1) < s.dmin)
    if state.obstacles.shape[1]:
        sd = signed_distance(pos, np.asarray(state.obstacles, np.float64), xp=np)
        pen = pen + o.obstacle_penalty * (sd.min(axis=-1) < s.dmin)
    if state.pred_pos.shape[1]:
        dp = np.linalg.norm(pos[:, :, None] - np.asarray(state.pred_pos)[:, None], axis=-1)
        pen = pen + o.predator_penalty * (dp.min(axis=-1) < s.dpred_min)
    return -(np.asarray(val) + effort) - pen


@pytest.mark.parametrize("scenario", ["basic", "obstacles", "predator", "collision3d"])
def test_rewards_are_the_mpc_objective_negated(scenario):
    env = make_env(scenario, **SMALL, collision_penalty=3.0)
    acts = actions_of(env, 4, 4) * 3.0  # some over the bound: the reward sees the bounded one
    traj = rollout(env, jax.random.PRNGKey(1), acts)
    for k in range(1, len(traj)):
        _, reward, state = traj[k]
        world = jax.tree.map(lambda x: x[None], state.world)
        acc = bound_norm(jnp.asarray(acts[k - 1])[None], env.amax)
        want = _stage_reference(env, world, acc)[0]
        np.testing.assert_allclose(reward, want, rtol=2e-5, atol=1e-3)
    assert np.isfinite(reward).all() and reward.std() > 0


def test_a_scenario_of_ones_own_and_the_token_observations():
    env = make_env("spacing", module=EXAMPLE, **SMALL)
    traj = rollout(env, jax.random.PRNGKey(0), actions_of(env, 0, 2))
    world = jax.tree.map(lambda x: x[None], traj[-1][2].world)
    acc = bound_norm(jnp.asarray(actions_of(env, 0, 2)[-1])[None], env.amax)
    np.testing.assert_allclose(traj[-1][1], _stage_reference(env, world, acc)[0], rtol=2e-5)
    tok = make_env("obstacles", encoding="tokens", **SMALL)
    obs, state = jitted(tok)[0](jax.random.PRNGKey(0))
    world = jax.tree.map(lambda x: x[None], state.world)
    want = encode(world, tok.scenario, "tokens", 4, tok.options.radius)[0]
    np.testing.assert_allclose(np.asarray(obs), np.asarray(want), rtol=1e-6, atol=1e-5)


def test_safety_filter_and_perturbations_as_options():
    plain = make_env("collision", **SMALL)
    noisy = make_env("collision", **SMALL, safety="cbf", perturb={"pos_noise": 0.5, "wind": 0.2})
    key = jax.random.PRNGKey(3)
    (o0, s0), (o1, s1) = jitted(plain)[0](key), jitted(noisy)[0](key)
    np.testing.assert_array_equal(np.asarray(s0.world.pos), np.asarray(s1.world.pos))
    assert not np.allclose(np.asarray(o0), np.asarray(o1))  # the observation is sensed
    np.testing.assert_array_equal(np.asarray(o0[:, :4]), np.asarray(o1[:, :4]))  # itself exact
    # Every agent heads for the flock's centre at full thrust: the filter keeps them apart.
    _, step = jitted(noisy)
    states, state = [], s1
    for _ in range(5):
        pos = state.world.pos
        a = bound_norm(10.0 * (jnp.mean(pos, axis=0) - pos), noisy.amax)
        obs, state, _, term, _, info = step(key, state, a)
        assert not bool(term) and int(info["collisions"]) == 0
        states.append(np.asarray(obs))
    state = s1
    for k in range(5):  # seeded perturbations: the same run again, the same observations
        pos = state.world.pos
        a = bound_norm(10.0 * (jnp.mean(pos, axis=0) - pos), noisy.amax)
        obs, state, *_ = step(key, state, a)
        np.testing.assert_array_equal(np.asarray(obs), states[k])


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"encoding": "pix"}, "encoding must be one of absolute, relative, tokens, got 'pix'"),
        ({"colour": 1}, "unknown environment option 'colour' (known: agents, collision_penalty"),
        ({"terminate_on": "fire"}, "terminate_on: unknown event 'fire' (known: collision, "),
        ({"neighbors": 9, "agents": 5}, "neighbors must be at most agents - 1 = 4, got 9"),
        ({"agents": 1}, "scenario.agents must be at least 2, got 1"),
        ({"safety": "wall"}, "safety.filter must be one of"),
        ({"pool": 0}, "pool must be an integer in [1, 100000], got 0"),
        ({"overrides": {"plant.colour": 1}}, "unknown config key 'plant.colour'"),
    ],
)
def test_bad_options_are_one_line_errors(options, message):
    with pytest.raises(ConfigError) as err:
        make_env("basic", **options)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


def test_unknown_scenario_is_a_one_line_error():
    with pytest.raises(ConfigError, match=r"^unknown scenario 'nosuch' \(known: basic, "):
        make_env("nosuch")
