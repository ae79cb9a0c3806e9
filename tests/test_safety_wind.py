"""The safety filter under a bounded disturbance and on the agent's own sensing
(docs/safety.md, "Under a bounded disturbance" and "On the agent's own sensing")."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from neuroflock.api import simulate
from neuroflock.controllers.base import make_controller
from neuroflock.controllers.guarantee import filter_guarantee
from neuroflock.controllers.safety import SafetyFiltered, braking_acc, braking_distance
from neuroflock.controllers.safety.barrier import segment_lipschitz
from neuroflock.controllers.safety.wrapper import make_filter
from neuroflock.core.config import RunConfig, override, validate
from neuroflock.core.errors import ConfigError
from neuroflock.core.geometry import signed_distance
from neuroflock.plants.point_mass import PointMass, point_mass_substeps
from neuroflock.scenarios import scenario_of
from neuroflock.simulation import Dynamics, world_step
from safety_reference import barrier_values
from test_safety import DMIN, N_AGENTS, _sample
from test_safety import make_filter as base_filter

BOUND = 0.3
"""safety.wind_bound of the property test (fraction of amax)."""
STEPS = 80


@dataclass(frozen=True)
class Nominal:
    """A controller of the protocol whose commands are drawn (``mode``: random up to
    amax, toward the centroid, junk up to 1e6), its key in the carry."""

    mode: int

    name = "nominal"

    def init(self, params, state):
        return jax.random.PRNGKey(0)

    def step(self, params, state, carry):
        key, sub = jax.random.split(carry)
        rnd = jax.random.uniform(sub, state.pos.shape, minval=-1.0, maxval=1.0)
        d = jnp.mean(state.pos, axis=1, keepdims=True) - state.pos
        toward = 1.5 * d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-6)
        acc = jax.lax.switch(self.mode, [lambda: 1.5 * rnd, lambda: toward, lambda: 1e6 * rnd])
        return acc, key


def wind_filter(n_obs: int):
    return dataclasses.replace(base_filter(2, n_obs > 0), wind=BOUND * 1.5)


@pytest.fixture(scope="module")
def wind_loops():
    """Per obstacle count: the filter, a jitted barrier and a jitted closed loop of the
    filtered plant under a per-agent constant disturbance ``(B, n, d)``."""
    out = {}
    dyn = Dynamics(PointMass(dim=2), 2.5, 1.875, False)
    for n_obs in (0, 3):
        f = wind_filter(n_obs)

        @partial(jax.jit, static_argnums=(0, 1, 2))
        def loop(f, n_obs, mode, state, wind):
            ctrl = SafetyFiltered(Nominal(mode), f)
            inner, counts, (_, v, u, started) = ctrl.init(None, state)
            # The filter measured the disturbance the step before (its estimate holds
            # from then on: the certificate's assumption; the first measurement is
            # test_the_filter_measures_a_constant_disturbance_in_one_step).
            carry = (inner, counts, (wind, v, u, started))

            def body(c, _):
                s, cc = c
                acc, cc = ctrl.step(None, s, cc)
                s, (ps, _, _, _, _) = world_step(dyn, s, acc, wind)
                gap = jnp.sqrt(jnp.sum((ps[:, :, :, None] - ps[:, :, None]) ** 2, -1))
                pair = jnp.min(gap + 1e9 * jnp.eye(N_AGENTS))
                obs = jnp.inf
                if n_obs:
                    many = jnp.broadcast_to(s.obstacles, (3, *s.obstacles.shape))
                    obs = jnp.min(signed_distance(ps, many, xp=jnp))
                return (s, cc), (pair, obs, jnp.max(jnp.abs(cc[2][0] - wind)))

            _, out = jax.lax.scan(body, (state, carry), None, length=STEPS)
            return out

        out[n_obs] = (f, jax.jit(partial(barrier_values, f)), partial(loop, f, n_obs))
    return out


@pytest.mark.parametrize("n_obs", [0, 3])
@settings(max_examples=4, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    mode=st.sampled_from(range(3)),
    level=st.floats(0.0, 1.0),
    angles=st.lists(st.floats(0.0, 2 * np.pi), min_size=1, max_size=N_AGENTS),
)
def test_property_no_constraint_violated_in_wind_up_to_the_bound(
    wind_loops, n_obs, seed, mode, level, angles
):
    """Any constant disturbance of norm up to wind_bound * amax on each agent (one
    direction for all when one angle is drawn, else one per agent): no pair and no
    obstacle closer than dmin at any plant step."""
    f, barrier, loop = wind_loops[n_obs]
    state = _sample(np.random.default_rng(seed), f, 2, n_obs, False, barrier)
    th = np.resize(np.asarray(angles), N_AGENTS)
    w = level * f.wind * np.stack([np.cos(th), np.sin(th)], -1)[None]
    pair, obs, est_err = (np.asarray(x) for x in loop(mode, state, jnp.asarray(w, jnp.float32)))
    assert pair.min() >= DMIN, f"pair distance {pair.min():.4f} (wind {level:.2f} of bound)"
    assert obs.min() >= DMIN, f"obstacle distance {obs.min():.4f}"
    assert est_err.max() < 1e-3  # the estimate stays on the disturbance


def test_the_unbounded_filter_is_not_robust_to_the_same_wind(wind_loops):
    """The property above can fail: today's filter (bound 0) in the same loop, a pair
    at rest dmin + 0.3 apart and winds pushing them together, comes closer than dmin."""
    f0 = dataclasses.replace(wind_filter(0), wind=0.0)
    dyn = Dynamics(PointMass(dim=2), 2.5, 1.875, False)
    pos = np.zeros((1, N_AGENTS, 2), np.float32)
    pos[0, :, 1] = 40.0 * np.arange(N_AGENTS)  # far apart but for agents 0 and 1
    pos[0, 1] = [DMIN + 0.3, 0.0]
    from test_safety import flock

    state = flock(pos, np.zeros_like(pos))
    w = np.zeros_like(pos)
    w[0, 0], w[0, 1] = [0.45, 0.0], [-0.45, 0.0]
    ctrl = SafetyFiltered(Nominal(0), f0)

    @jax.jit
    def run(state):
        def body(c, _):
            s, cc = c
            acc, cc = ctrl.step(None, s, cc)
            s, (ps, *_) = world_step(dyn, s, acc, jnp.asarray(w))
            return (s, cc), jnp.min(jnp.linalg.norm(ps[:, 0, 0] - ps[:, 0, 1], axis=-1))

        return jax.lax.scan(body, (state, ctrl.init(None, state)), None, length=40)[1]

    assert float(jnp.min(run(state))) < DMIN


def test_the_filter_measures_a_constant_disturbance_in_one_step():
    f = wind_filter(0)
    ctrl = SafetyFiltered(Nominal(0), f)
    rng = np.random.default_rng(0)
    from test_safety import flock

    pos = (10.0 * np.arange(N_AGENTS))[None, :, None] * np.ones((1, N_AGENTS, 2))
    state = flock(pos, rng.uniform(-0.5, 0.5, (1, N_AGENTS, 2)))
    w = jnp.asarray(rng.uniform(-0.3, 0.3, (1, N_AGENTS, 2)), jnp.float32)
    dyn = Dynamics(PointMass(dim=2), 2.5, 1.875, False)
    carry = ctrl.init(None, state)
    acc, carry = ctrl.step(None, state, carry)
    assert np.all(np.asarray(carry[2][0]) == 0.0)  # nothing measured before a step
    state, _ = world_step(dyn, state, acc, w)
    acc, carry = ctrl.step(None, state, carry)
    np.testing.assert_allclose(np.asarray(carry[2][0]), np.asarray(w), atol=2e-5)


def test_braking_with_the_reserve_stops_in_any_constant_wind():
    """Braking at amax (1 - bound) with the measured wind cancelled is today's braking
    law for a weaker actuator: the agent stops within its (longer) braking distance."""
    f = wind_filter(0)
    w = jnp.asarray([[[0.3, -0.3]]], jnp.float32)
    vel = jnp.asarray([[[2.0, 0.0]]], jnp.float32)
    pos = jnp.zeros_like(vel)
    for _ in range(20):
        cmd = braking_acc(vel, f) - w
        pos, vel, _, _ = point_mass_substeps(
            pos, vel, cmd, dt=f.dt, eta=f.eta, vmax=f.vmax, amax=f.amax, extra=w
        )
    assert float(jnp.max(jnp.abs(vel))) < 1e-5
    assert abs(float(pos[0, 0, 0]) - float(braking_distance(2.0, f, np))) < 1e-4
    assert float(braking_distance(2.0, f, np)) > float(
        braking_distance(2.0, dataclasses.replace(f, wind=0.0), np)
    )


def test_wind_bound_zero_is_todays_filter():
    """safety.wind_bound = 0 (the default) and sensing = exact build today's filter: no
    wind term, no sensing margins, today's carry (the runs are bit-identical: the
    fields below are all that the new code branches on)."""
    cfg = override(RunConfig(), {"safety.filter": "cbf", "scenario.name": "obstacles"})
    f = make_filter(cfg, scenario_of(cfg))
    assert (f.wind, f.sense_pos, f.sense_seg, f.sense_obs, f.agent_sensing) == (
        0.0,
        0.0,
        0.0,
        0.0,
        False,
    )
    assert f.brake_amax == f.amax
    ctrl = make_controller(cfg, scenario_of(cfg))[0]
    assert isinstance(ctrl, SafetyFiltered)
    short = override(cfg, {"time": 3.0, "scenario.agents": 8})
    a = simulate(short).trajectory.pos
    b = simulate(override(short, {"safety.wind_bound": 0.0})).trajectory.pos
    np.testing.assert_array_equal(a, b)


def test_the_guarantee_covers_wind_within_the_bound_only():
    base = override(RunConfig(), {"safety.filter": "cbf", "perturb.wind": 0.3})
    assert filter_guarantee(base)[0] == "none"
    assert filter_guarantee(override(base, {"safety.wind_bound": 0.3})) == ("proved", "")
    gusts = override(base, {"safety.wind_bound": 0.3, "perturb.wind_tau": 5.0})
    assert "wind_tau" in filter_guarantee(gusts)[1]
    above = override(base, {"safety.wind_bound": 0.2})
    assert "beyond safety.wind_bound 0.2" in filter_guarantee(above)[1]


def test_wind_bound_must_leave_braking_authority():
    with pytest.raises(ConfigError, match="wind_bound"):
        validate(override(RunConfig(), {"safety.wind_bound": 1.0}))


# --- on the agent's own sensing ------------------------------------------------------

AGENT_SENSING = {
    "safety.filter": "cbf",
    "safety.sensing": "agent",
    "perturb.pos_noise": 0.2,
    "perturb.vel_noise": 0.2,
    "perturb.delay": 2,
    "perturb.predict": "constant_velocity",
}
"""Noise 0.2 and delay 2 with the constant-velocity predictor, the filter on the
agent's own sensing."""


def test_agent_sensing_margins_follow_the_stated_bounds():
    cfg = override(RunConfig(), AGENT_SENSING)
    f = make_filter(cfg, scenario_of(cfg))
    # 3 SDs of noise, moved on 0.6 time units by a velocity 3 SDs off, and what an
    # acceleration of amax over 6 plant steps leaves of constant velocity.
    e_pos = 0.6 + 0.6 * 0.6 + 0.01 * 1.5 * 21
    e_vel = 0.6 + 0.6 * 1.5
    assert f.agent_sensing and f.sense_pos == pytest.approx(e_pos)
    assert f.sense_seg == pytest.approx(e_pos + segment_lipschitz(f) * e_vel)
    assert f.sense_obs == pytest.approx(0.6)
    with pytest.raises(ConfigError, match="predict"):
        make_filter(override(cfg, {"perturb.predict": "relative_velocity"}), scenario_of(cfg))


def test_segment_lipschitz_bounds_the_far_end():
    f = base_filter(2)
    lip = segment_lipschitz(f)
    rng = np.random.default_rng(1)
    v1 = rng.uniform(-1.4, 1.4, (2000, 2))
    v2 = np.clip(v1 + rng.normal(0, 0.3, v1.shape), -1.4, 1.4)

    def end(v):
        s = np.linalg.norm(v, axis=-1, keepdims=True)
        return braking_distance(s, f, np) * v / np.maximum(s, 1e-12)

    moved = np.linalg.norm(end(v1) - end(v2), axis=-1)
    assert np.all(moved <= lip * np.linalg.norm(v1 - v2, axis=-1) + 1e-9)


def test_agent_sensing_keeps_pairs_apart_under_noise_and_delay():
    """A tight flock, noise 0.2 and delay 2 with the constant-velocity predictor: the
    filter on the agents' own views keeps every pair at least dmin apart."""
    cfg = override(
        RunConfig(),
        {
            "controller": "reynolds",
            "scenario.agents": 10,
            "runs": 2,
            "time": 12.0,
            **AGENT_SENSING,
        },
    )
    r = simulate(cfg)
    pos = np.asarray(r.trajectory.pos)
    gap = np.linalg.norm(pos[:, :, :, None] - pos[:, :, None], axis=-1)
    gap[:, :, np.arange(10), np.arange(10)] = np.inf
    assert gap.min() >= DMIN
    # Delay alone (one delayed state shared by all): every agent filters its own copy.
    quiet = {"perturb.pos_noise": 0.0, "perturb.vel_noise": 0.0, "perturb.predict": "none"}
    shared = simulate(override(cfg, {**quiet, "time": 6.0}))
    pos = np.asarray(shared.trajectory.pos)
    gap = np.linalg.norm(pos[:, :, :, None] - pos[:, :, None], axis=-1)
    gap[:, :, np.arange(10), np.arange(10)] = np.inf
    assert gap.min() >= DMIN
