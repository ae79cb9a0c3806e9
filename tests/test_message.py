"""The message-passing controller (issue #41): relabelling and token order exact,
locality in sensing hops (bit-unchanged beyond M + 1), padding, parameter count."""

from __future__ import annotations

import dataclasses
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.controllers.message import MessageDNC, make_message, message_params
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.state import FlockState
from neuroflock.learning import message, tokens
from neuroflock.learning.features import feature_size
from neuroflock.scenarios import get_scenario, initial_state

K = 6
RADIUS = 4.0
ROUNDS = 2


def _spec(carry: bool) -> message.MessageSpec:
    scen = get_scenario("basic")
    f = feature_size(scen, K, "tokens")
    return message.MessageSpec(f, 2, K, hidden=16, layers=1, rounds=ROUNDS, width=4, carry=carry)


@pytest.fixture(scope="module", params=[False, True], ids=["no-carry", "carry"])
def ctrl(request):
    """An untrained controller (random normalisers), its params and a jitted step."""
    spec = _spec(request.param)
    rng = np.random.default_rng(0)
    f = spec.inputs
    t = spec.token_size
    # One mean and std per token value, shared by every slot (as fit_token_normalizer);
    # the mask stays 0 / 1.
    tok_mean, tok_std = rng.normal(size=t) * 0.1, 1.0 + rng.random(t)
    tok_mean[0], tok_std[0] = 0.0, 1.0
    ctx = f - K * t
    x_norm = (
        np.concatenate([np.tile(tok_mean, K), rng.normal(size=ctx) * 0.1]),
        np.concatenate([np.tile(tok_std, K), 1.0 + rng.random(ctx)]),
    )
    params = message_params(message.init_params(spec, 1), x_norm, (np.zeros(2), np.ones(2)))
    c = make_message(spec, get_scenario("basic"), RADIUS, 1e6)  # no bound: raw outputs
    step = jax.jit(c.step)
    return c, params, step


def _line_state(agents: int = 24, flocks: int = 2) -> FlockState:
    """Agents strung along x (spacing about 1.3): the sensing graph has many hops."""
    cfg = RunConfig(scenario=ScenarioConfig(name="basic", agents=agents), runs=flocks, seed=3)
    s = initial_state(cfg)
    rng = np.random.default_rng(5)
    x = np.arange(agents) * 1.3 + rng.uniform(-0.2, 0.2, (flocks, agents))
    y = rng.uniform(-0.3, 0.3, (flocks, agents))
    pos = np.stack([x, y], axis=-1).astype(np.float32)
    return s.replace(pos=jnp.asarray(pos))


def _carry(c: MessageDNC, state: FlockState, seed: int = 2):
    if not c.spec.carry:
        return ()
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.normal(size=(state.batch, state.agents, c.spec.width)), jnp.float32)


def _hops(c: MessageDNC, state: FlockState, flock: int, src: int) -> np.ndarray:
    """Sensing hops from ``src`` (i senses j: j in i's tokens in view), by BFS."""
    feats, idx = c.graph(state)
    t = c.spec.token_size
    k = idx.shape[-1]
    mask = np.asarray(feats)[flock, :, : k * t : t] > 0.5
    nbr = np.asarray(idx)[flock]
    hops = np.full(state.agents, 10**6)
    hops[src] = 0
    todo = deque([src])
    while todo:
        i = todo.popleft()
        for j in nbr[i][mask[i]]:
            if hops[j] > hops[i] + 1:
                hops[j] = hops[i] + 1
                todo.append(j)
    return hops


def test_param_count_matches_the_module():
    for carry in (False, True):
        spec = _spec(carry)
        assert message.param_count(spec) == message.count_leaves(message.init_params(spec))
    spec = dataclasses.replace(_spec(True), hazard_tokens=4, inputs=_spec(True).inputs + 20)
    assert message.param_count(spec) == message.count_leaves(message.init_params(spec))
    assert _spec(False).bytes_per_step == 4 * 4 * ROUNDS


def test_relabelling_permutes_the_outputs(ctrl):
    c, params, step = ctrl
    cfg = RunConfig(scenario=ScenarioConfig(name="basic", agents=24), runs=2, seed=7)
    s = initial_state(cfg)
    carry = _carry(c, s)
    perm = np.random.default_rng(1).permutation(s.agents)
    sp = s.replace(pos=s.pos[:, perm], vel=s.vel[:, perm])
    cp = carry[:, perm] if c.spec.carry else ()
    acc, new = step(params, s, carry)
    acc_p, new_p = step(params, sp, cp)
    np.testing.assert_allclose(np.asarray(acc_p), np.asarray(acc)[:, perm], rtol=0, atol=1e-6)
    if c.spec.carry:
        np.testing.assert_allclose(np.asarray(new_p), np.asarray(new)[:, perm], atol=1e-6)
    assert float(jnp.max(jnp.abs(acc))) > 1e-3  # not trivially zero


def test_token_order_does_not_matter(ctrl):
    """Permuting an agent's kNN slots (tokens and indices together) changes nothing."""
    c, params, _ = ctrl
    s = _line_state()
    feats, idx = c.graph(s)
    k, t = idx.shape[-1], c.spec.token_size
    order = np.random.default_rng(3).permutation(k)
    tok = feats[..., : k * t].reshape(*feats.shape[:-1], k, t)[..., order, :]
    feats_p = jnp.concatenate([tok.reshape(*feats.shape[:-1], -1), feats[..., k * t :]], -1)
    net = jax.jit(c.network)
    y, _ = net(params, feats, idx, _carry(c, s))
    y_p, _ = net(params, feats_p, idx[..., order], _carry(c, s))
    np.testing.assert_allclose(np.asarray(y_p), np.asarray(y), rtol=0, atol=1e-6)


def test_locality_in_sensing_hops(ctrl):
    """Agent 0's output is bit-unchanged when an agent beyond M + 1 sensing hops changes
    velocity (the graph stays), or beyond M hops changes its carried state; changing
    one at M + 1 (velocity) or M (carry) hops does change it."""
    c, params, step = ctrl
    s = _line_state()
    carry = _carry(c, s)
    hops = _hops(c, s, flock=0, src=0)
    far, edge = int(np.argmax(hops > ROUNDS + 1)), int(np.argmax(hops == ROUNDS + 1))
    assert hops[far] > ROUNDS + 1 and hops[edge] == ROUNDS + 1
    base, _ = step(params, s, carry)
    for q, changes in ((far, False), (edge, True)):
        s_q = s.replace(vel=s.vel.at[0, q].add(jnp.array([0.7, -0.4])))
        out, _ = step(params, s_q, carry)
        same = bool(jnp.array_equal(out[0, 0], base[0, 0]))
        assert same != changes, (q, hops[q])
    if c.spec.carry:
        far_c, edge_c = int(np.argmax(hops > ROUNDS)), int(np.argmax(hops == ROUNDS))
        for q, changes in ((far_c, False), (edge_c, True)):
            out, _ = step(params, s, carry.at[0, q].add(0.9))
            assert bool(jnp.array_equal(out[0, 0], base[0, 0])) != changes, (q, hops[q])


def test_padding_changes_nothing(ctrl):
    """Tokens out of view (beyond the radius, or beyond a flock of 5 < K + 1) may hold
    any values: the outputs are bit-unchanged."""
    c, params, _ = ctrl
    net = jax.jit(c.network)
    for agents in (5, 24):
        s = _line_state(agents) if agents > 5 else _line_state(5)
        feats, idx = c.graph(s)
        t = c.spec.token_size
        tok = feats[..., : K * t].reshape(*feats.shape[:-1], K, t)
        out_of_view = tok[..., :1] < 0.5
        assert bool(jnp.any(out_of_view))
        noise = jax.random.normal(jax.random.key(agents), tok.shape) * 5
        garbage = jnp.where(out_of_view, noise.at[..., 0].set(0.0), tok)
        feats_g = jnp.concatenate([garbage.reshape(*feats.shape[:-1], -1), feats[..., K * t :]], -1)
        y, _ = net(params, feats, idx, _carry(c, s))
        y_g, _ = net(params, feats_g, idx, _carry(c, s))
        assert bool(jnp.array_equal(y, y_g))


def test_bad_spec_is_refused():
    with pytest.raises(ValueError, match="sizes must be positive"):
        message.MessageSpec(10, 2, 0)
    with pytest.raises(ValueError, match="no context"):
        message.MessageSpec(tokens.token_size(2) * 4, 2, 4)
