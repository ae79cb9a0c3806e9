"""The feature encoder shared by data generation and the neural controller (SPEC section 4)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.state import FlockState
from neuroflock.learning import features
from neuroflock.learning.features import (
    ENCODINGS,
    SLOT_ENCODINGS,
    ControlSteps,
    encode_trajectory,
    feature_names,
    feature_size,
)
from neuroflock.scenarios import get_scenario, initial_state
from neuroflock.scenarios.obstacles import nearest_obstacle

SCENARIOS = ("basic", "collision", "obstacles", "predator", "basic3d")

# Jitted as the neural controller and the data generator run it (eager dispatch of the
# obstacle geometry compiles every primitive separately: seconds per test).
encode = jax.jit(features.encode, static_argnames=("scenario", "encoding", "neighbors"))
neighbor_slots = jax.jit(features.neighbor_slots, static_argnames="neighbors")


@functools.cache
def _state(name: str, agents: int = 12, runs: int = 2, seed: int = 3) -> FlockState:
    """A seeded state of ``name`` with a moving predator (so its velocity is not zero)."""
    cfg = RunConfig(scenario=ScenarioConfig(name=name, agents=agents), runs=runs, seed=seed)
    s = initial_state(cfg)
    if s.pred_pos.shape[1]:
        s = s.replace(pred_vel=jnp.full_like(s.pred_vel, 0.7).at[..., 1].set(-1.1))
    return s


@pytest.mark.parametrize(
    ("name", "size"),
    [("basic", 24), ("collision", 24), ("obstacles", 38), ("predator", 28), ("basic3d", 36)],
)
def test_feature_sizes(name, size):
    scen = get_scenario(name)
    assert feature_size(scen) == size
    assert len(feature_names(scen)) == size
    for encoding in SLOT_ENCODINGS:
        assert encode(_state(name), scen, encoding).shape == (2, 12, size)


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("encoding", ENCODINGS)
def test_permuting_agents_only_permutes_samples(name, encoding):
    scen = get_scenario(name)
    s = _state(name)
    perm = np.random.default_rng(0).permutation(s.agents)
    permuted = s.replace(pos=s.pos[:, perm], vel=s.vel[:, perm])
    f = np.asarray(encode(s, scen, encoding))
    fp = np.asarray(encode(permuted, scen, encoding))
    np.testing.assert_array_equal(fp, f[:, perm])


@pytest.mark.parametrize("name", SCENARIOS)
def test_self_slot_holds_the_agent_itself(name):
    """Slot 0 is the agent (the authors' DNC.py put the nearest neighbour there)."""
    scen = get_scenario(name)
    s = _state(name)
    d = scen.dim
    absolute = np.asarray(encode(s, scen, "absolute"))
    relative = np.asarray(encode(s, scen, "relative"))
    np.testing.assert_array_equal(absolute[..., :d], np.asarray(s.pos))
    np.testing.assert_array_equal(absolute[..., d : 2 * d], np.asarray(s.vel))
    np.testing.assert_array_equal(relative[..., :d], 0.0)
    np.testing.assert_array_equal(relative[..., d : 2 * d], np.asarray(s.vel))
    # slot 1 is the nearest other agent, not the agent itself
    slot = (3 if scen.has_obstacles else 2) * d
    nearest = absolute[..., slot : slot + d]
    pos = np.asarray(s.pos)
    dist = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    for b in range(len(dist)):
        np.fill_diagonal(dist[b], np.inf)
    np.testing.assert_array_equal(nearest, np.take_along_axis(pos, dist.argmin(-1)[..., None], 1))


def test_neighbours_sorted_by_distance_with_ties_to_lower_index():
    # Agent 0 at the origin; agents 4, 2, 1, 3 all exactly 1 away; agent 5 at 2.
    pos = np.array(
        [[0, 0], [0, 1], [-1, 0], [0, -1], [1, 0], [2, 0], [0, 3], [5, 5], [-4, 4]],
        np.float32,
    )
    slots = np.asarray(neighbor_slots(jnp.asarray(pos[None]), 5))[0]
    assert slots[0].tolist() == [0, 1, 2, 3, 4, 5]
    # Random flocks: slots 1..N are the N nearest, in non-decreasing distance order,
    # and equal to a stable argsort (lower index first among equals).
    p = np.asarray(_state("basic", agents=20, runs=3).pos)
    slots = np.asarray(neighbor_slots(jnp.asarray(p), 5))
    for b in range(3):
        d2 = np.sum((p[b][:, None] - p[b][None]) ** 2, axis=-1)
        np.fill_diagonal(d2, np.inf)
        order = np.argsort(d2, axis=1, kind="stable")[:, :5]
        np.testing.assert_array_equal(slots[b, :, 1:], order)
        assert np.all(np.diff(np.take_along_axis(d2, slots[b, :, 1:], 1), axis=1) >= 0)


def _translate(s: FlockState, t: np.ndarray) -> FlockState:
    obstacles = np.asarray(s.obstacles).copy()
    obstacles[..., 1:3] += t[:2]  # centres move (2D only); kind, sizes and angle do not
    return s.replace(
        pos=s.pos + t,
        pred_pos=s.pred_pos + t,
        obstacles=jnp.asarray(obstacles),
        target=s.target + t,
    )


@pytest.mark.parametrize("name", SCENARIOS)
def test_relative_encoding_is_translation_invariant(name):
    scen = get_scenario(name)
    s = _state(name)
    t = np.array([37.5, -12.25, 3.0][: scen.dim], np.float32)
    moved = _translate(s, t)
    f, fm = encode(s, scen, "relative"), encode(moved, scen, "relative")
    np.testing.assert_allclose(np.asarray(fm), np.asarray(f), atol=2e-4)
    # the paper's absolute encoding is not (a sanity check that the test can fail)
    assert not np.allclose(encode(moved, scen, "absolute"), encode(s, scen, "absolute"))


def test_obstacle_block_is_each_slots_closest_obstacle_point():
    scen = get_scenario("obstacles")
    s = _state("obstacles")
    f = np.asarray(encode(s, scen, "relative"))
    slots = np.asarray(neighbor_slots(s.pos, 5))
    _, point = jax.jit(nearest_obstacle)(s.pos, s.obstacles)
    point, pos = np.asarray(point), np.asarray(s.pos)
    for slot in range(6):
        got = f[..., slot * 6 + 4 : slot * 6 + 6]
        idx = slots[..., slot]
        want = np.take_along_axis(point, idx[..., None], 1) - pos
        np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(f[..., 36:38], np.asarray(s.target)[:, None] - pos, atol=1e-5)


def test_encode_trajectory_equals_encode_at_every_step():
    scen = get_scenario("predator")
    s = _state("predator", runs=2)
    steps = 4
    rng = np.random.default_rng(1)
    pos = np.asarray(s.pos)[:, None] + rng.normal(size=(2, steps, 12, 2)).astype(np.float32)
    vel = rng.normal(size=(2, steps, 12, 2)).astype(np.float32)
    pp = np.asarray(s.pred_pos)[:, None] + rng.normal(size=(2, steps, 1, 2)).astype(np.float32)
    pv = rng.normal(size=(2, steps, 1, 2)).astype(np.float32)
    steps_in = ControlSteps(pos, vel, pp, pv, s.obstacles, s.target)
    got = np.asarray(encode_trajectory(steps_in, scenario=scen))
    for k in range(steps):
        state = dataclasses.replace(
            s,
            pos=jnp.asarray(pos[:, k]),
            vel=jnp.asarray(vel[:, k]),
            pred_pos=jnp.asarray(pp[:, k]),
            pred_vel=jnp.asarray(pv[:, k]),
        )
        np.testing.assert_array_equal(got[:, k], np.asarray(encode(state, scen)))


def test_bad_arguments():
    scen = get_scenario("basic")
    with pytest.raises(ValueError, match="unknown encoding"):
        features.encode(_state("basic"), scen, "polar")
    with pytest.raises(ValueError, match="dimension"):
        features.encode(_state("basic3d"), scen)


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_hazard_distance_is_each_agents_distance_to_its_hazard(encoding):
    # Obstacles: the distance to the agent's closest obstacle boundary point; predator:
    # to the predator. Both read from the features alone, under either encoding.
    s = _state("obstacles")
    _, point = jax.jit(nearest_obstacle)(s.pos, s.obstacles)
    want = np.linalg.norm(np.asarray(point - s.pos), axis=-1)
    x = np.asarray(encode(s, get_scenario("obstacles"), encoding))
    got = features.hazard_distance(x, get_scenario("obstacles"), encoding)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert got.shape == s.pos.shape[:2] and np.ptp(got) > 1.0  # not a constant
    s = _state("predator")
    want = np.linalg.norm(np.asarray(s.pred_pos[:, :1] - s.pos), axis=-1)
    x = np.asarray(encode(s, get_scenario("predator"), encoding))
    np.testing.assert_allclose(
        features.hazard_distance(x, get_scenario("predator"), encoding), want, rtol=1e-5
    )


def test_hazard_distance_of_a_scenario_without_hazards_and_of_wrong_features():
    x = np.zeros((3, feature_size(get_scenario("basic"))), np.float32)
    assert features.hazard_distance(x, get_scenario("basic")) is None
    with pytest.raises(ValueError, match="has 38"):
        features.hazard_distance(x, get_scenario("obstacles"))
