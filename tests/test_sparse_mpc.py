"""CMPC on neighbour lists (issue #18, large flocks): same objective as the dense arrays.

The lists (:mod:`neuroflock.costs.pairs`) are rebuilt once per control step and hold
every pair that any admissible plan can bring within the pair terms' cutoff. Checked
here, in float64: the list path's value and hand gradient equal the dense path's and
``jax.grad`` of the reference objective on flocks of 30 and 200 agents (uniform,
clustered, and pairs sitting exactly at r, dmin and the lists' reach); the drift bound
is tight and no plan brings an unlisted pair within the cutoff; an overflowing list runs
the dense path; ``auto`` picks the layout by flock size. Controllers are static jit
arguments, so equal controllers share one compilation.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import ref_vg, vg
from neuroflock.controllers import make_controller
from neuroflock.controllers import mpc as mpc_mod
from neuroflock.core.config import MPCConfig, RunConfig, ScenarioConfig, override
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import FlockState
from neuroflock.costs import builtin, pairs
from neuroflock.costs.base import CostTerm, CostWeights, Part, Planar, World
from neuroflock.scenarios import scenario_of

T = 3  # control steps of the horizon (the default 6 only costs time here)
B = 2
R, DMIN = 3.75, 2.0  # the CMPC defaults: separation cutoff and collision distance


def controller(scenario: str, n: int, mode: str, **mpc: object) -> mpc_mod.CMPC:
    """CMPC for ``n`` agents with ``pairs = mode``; ``mpc`` overrides ``cmpc.*``."""
    cfg = RunConfig(
        scenario=ScenarioConfig(name=scenario, agents=n),
        controller="cmpc",
        cmpc=MPCConfig(horizon=T, iterations=8),
    )
    cfg = override(cfg, {f"cmpc.{k}": v for k, v in mpc.items()})
    ctrl = make_controller(cfg, scenario_of(cfg))[0]
    return dataclasses.replace(ctrl, pairs=mode)


def make_state(pos: np.ndarray, vel: np.ndarray, scenario: str) -> FlockState:
    """``pos``, ``vel`` ``(B, n, 2)``; obstacles / predator / target among the agents."""
    rng = np.random.default_rng(99)
    obstacles = np.zeros((B, 0, 6))
    if scenario == "obstacles":
        rows = [[0, 1.0, 0.5, 1.5, 0, 0], [1, -2.0, -1.0, 1.0, 2.0, 0.6], [-1, 0, 0, 0, 0, 0]]
        obstacles = np.tile(np.array(rows, float), (B, 1, 1))
    pp = pv = pa = np.zeros((B, 0, 2))
    if scenario == "predator":
        pp, pv, pa = (rng.uniform(-2.0, 2.0, (B, 1, 2)) for _ in range(3))
    target = np.full((B, 2), 20.0) if scenario == "obstacles" else np.zeros((B, 2))
    f = jnp.asarray
    return FlockState(f(pos), f(vel), f(pp), f(pv), f(pa), f(obstacles), f(target))


def velocities(rng: np.random.Generator, n: int) -> np.ndarray:
    """Speeds 0.2-1.95 (near vmax = 2, so the speed bound binds), one agent at 2.3."""
    vel = rng.normal(size=(B, n, 2))
    vel *= rng.uniform(0.2, 1.95, (B, n, 1)) / np.linalg.norm(vel, axis=-1, keepdims=True)
    vel[:, 0] *= 2.3 / np.linalg.norm(vel[:, 0], axis=-1, keepdims=True)  # above vmax
    return vel


def uniform_flock(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Crowded uniform flock (3 agents per 10 m^2): pairs inside dmin and inside r."""
    rng = np.random.default_rng(seed)
    side = math.sqrt(n / 0.3)
    return rng.uniform(-side / 2, side / 2, (B, n, 2)), velocities(rng, n)


def clustered_flock(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Four tight Gaussian clusters (sd 2.5 m) far apart: many candidates per agent."""
    rng = np.random.default_rng(seed)
    centres = np.array([[-30.0, 0.0], [30.0, 0.0], [0.0, 30.0], [0.0, -30.0]])
    pos = centres[rng.integers(0, 4, (B, n))] + rng.normal(scale=2.5, size=(B, n, 2))
    return pos, velocities(rng, n)


def reach(vel: np.ndarray, cutoff: float, ctrl: mpc_mod.CMPC) -> np.ndarray:
    """The lists' candidate radius ``(B, n, n)`` of every pair, as the build computes it."""
    plant = ctrl.plant
    d = np.asarray(
        pairs.drift_bound(
            jnp.asarray(vel),
            dt=plant.dt,
            substeps=T * plant.eta,
            amax=ctrl.solver.amax,
            vmax=plant.vmax,
        )
    )
    rel, ab = pairs.SLACK
    return (cutoff + (d[:, :, None] + d[:, None, :])) * (1 + rel) + ab


def edge_flock(n: int, ctrl: mpc_mod.CMPC) -> tuple[np.ndarray, np.ndarray]:
    """Pairs exactly at r, at dmin, and just inside / outside the lists' reach.

    A row-major lattice with spacing r (every lattice neighbour exactly at the cutoff);
    the second agent of each flock sits exactly dmin from the first; the last two
    agents are parked far away, one pair straddling the reach by 1e-9 m each way.
    """
    cols = math.ceil(math.sqrt(n - 2))
    k = np.arange(n - 2)
    lattice = R * np.stack([k % cols, k // cols], axis=-1).astype(float)
    lattice[1] = lattice[0] + np.array([0.0, DMIN])  # exactly dmin from agent 0
    vel = np.zeros((B, n, 2))
    vel[:, : n - 2, 0] = 0.5  # a common drift: no relative motion in the lattice
    vel[:, n - 2 :, 1] = 0.5
    r0 = float(reach(vel, R, ctrl)[0, n - 2, n - 1])  # the two parked agents
    far = np.array([[500.0, 0.0], [500.0, r0 - 1e-9]])
    pos = np.stack([np.concatenate([lattice, far])] * B)
    pos[1, n - 1, 1] = r0 + 1e-9  # flock 1: just outside
    return pos, vel


def random_x(n: int, seed: int = 3) -> jax.Array:
    """Accelerations ``(T, 2, B, n)`` strictly inside the amax ball (on its surface the
    reference's acceleration bound has a kink the hand gradient, inside it, omits)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(T, 2, B, n))
    scale = rng.uniform(0.1, 0.95, (T, 1, B, n)) * 1.5
    return jnp.asarray(x * scale / np.linalg.norm(x, axis=1, keepdims=True))


@partial(jax.jit, static_argnums=0)
def lists(ctrl, state):
    ctx = ctrl.context(state)
    return ctx.pairs, ctx.pair_mask, ctx.pair_count


@partial(jax.jit, static_argnums=0)
def step(ctrl, state, carry):
    return ctrl.step((), state, carry)


def assert_same(got: tuple, want: tuple, rtol: float = 1e-11) -> None:
    f, g = got
    fr, gr = want
    np.testing.assert_allclose(f, fr, rtol=rtol)
    np.testing.assert_allclose(g, gr, rtol=1e-8, atol=1e-11 * float(jnp.max(jnp.abs(gr))))


# (scenario, penalty form, separation in J2-J4, flock): both pair terms, their cutoff r
# or dmin alone, the three penalty forms, the predator's pullback.
# The obstacle and target terms never see the lists (test_mpc.py covers them).
CASES_30 = [
    ("basic", "smooth", True, "uniform"),
    ("collision", "exact", False, "clustered"),
    ("predator", "eps", True, "clustered"),
]


@pytest.mark.parametrize(("scenario", "form", "sep", "kind"), CASES_30)
def test_list_equals_dense_and_autodiff_30(scenario: str, form: str, sep: bool, kind: str) -> None:
    """30 agents: list value and gradient = dense = jax.grad of the reference."""
    with jax.enable_x64(True):
        kw = {"penalty_form": form, "separation_all": sep}
        ctrl = controller(scenario, 30, "list", **kw)
        dense = controller(scenario, 30, "dense", **kw)
        pos, vel = (uniform_flock if kind == "uniform" else clustered_flock)(30)
        state = make_state(pos, vel, scenario)
        _, mask, count = lists(ctrl, state)
        assert int(count) <= ctrl.pair_slots and not bool(jnp.all(mask))
        x = random_x(30)
        got = vg(ctrl, x, state)
        assert_same(got, vg(dense, x, state))
        assert_same(got, ref_vg(ctrl, x, state), rtol=1e-10)


@pytest.fixture(scope="module")
def big():
    """The 200-agent controllers (list with room for the clustered flock, dense)."""
    kw = {"penalty_form": "exact", "separation_all": True}
    return controller("collision", 200, "list", **kw), controller("collision", 200, "dense", **kw)


@pytest.mark.parametrize("kind", ["uniform", "clustered", "edge"])
def test_list_equals_dense_and_autodiff_200(big, kind: str) -> None:
    """200 agents, J2 with separation: list = dense = jax.grad, the active pair terms on."""
    ctrl, dense = big
    ctrl = dataclasses.replace(ctrl, pair_slots=120)  # the clustered flock's lists fit
    with jax.enable_x64(True):
        if kind == "edge":
            pos, vel = edge_flock(200, ctrl)
        else:
            pos, vel = (uniform_flock if kind == "uniform" else clustered_flock)(200)
        state = make_state(pos, vel, "collision")
        idx, mask, count = (np.asarray(a) for a in lists(ctrl, state))
        assert int(count) <= 120
        x = random_x(200, seed=5)
        got = vg(ctrl, x, state)
        assert_same(got, vg(dense, x, state))
        assert_same(got, ref_vg(ctrl, x, state), rtol=1e-10)
        # The lists are symmetric and hold exactly the candidates.
        listed = np.zeros((B, 200, 200), bool)
        b, i, k = np.nonzero(mask)
        listed[b, i, idx[b, i, k]] = True
        np.testing.assert_array_equal(listed, np.swapaxes(listed, 1, 2))
        if kind == "clustered":
            assert int(count) > 48  # more than the default slots: a real stress
        if kind == "edge":
            # The parked pair: listed in flock 0 (1e-9 m inside the reach), not in flock 1.
            assert listed[0, 198, 199] and not listed[1, 198, 199]
            # Lattice neighbours at exactly r are listed (they can come closer).
            assert listed[0, 2, 3] and listed[1, 2, 3]


def test_drift_bound_is_tight_and_no_plan_reaches_an_unlisted_pair() -> None:
    """An agent accelerating at amax from -v (never speed-clipped) deviates by exactly
    the drift bound; random saturated plans never bring an unlisted pair within r."""
    with jax.enable_x64(True):
        ctrl = controller("collision", 30, "list", separation_all=True)
        plant = ctrl.plant
        m = T * plant.eta
        e = np.array([1.0, 0.0])
        v0 = -0.5 * plant.amax * m * plant.dt * e  # ends at +v0: |v| <= vmax throughout
        acc = jnp.asarray(np.broadcast_to(plant.amax * e, (T, 1, 1, 2)))
        ps, _ = plant.predict(jnp.zeros((1, 1, 2)), jnp.asarray(v0[None, None]), acc)
        dev = float(jnp.linalg.norm(ps[-1, 0, 0] - v0 * m * plant.dt))
        bound = float(
            pairs.drift_bound(
                jnp.asarray(v0[None, None]), dt=plant.dt, substeps=m, amax=plant.amax, vmax=2.0
            )[0, 0]
        )
        assert math.isclose(dev, bound, rel_tol=1e-12)

        pos, vel = uniform_flock(30, seed=7)
        state = make_state(pos, vel, "collision")
        idx, mask, _ = (np.asarray(a) for a in lists(ctrl, state))
        listed = np.zeros((B, 30, 30), bool)
        b, i, k = np.nonzero(mask)
        listed[b, i, idx[b, i, k]] = True
        rng = np.random.default_rng(8)
        # 64 plans: random directions at |a| = amax, half of them constant over the horizon.
        a = rng.normal(size=(64, T, B, 30, 2))
        a[::2] = a[::2, :1]
        a *= plant.amax / np.linalg.norm(a, axis=-1, keepdims=True)
        predict = jax.jit(jax.vmap(plant.predict, in_axes=(None, None, 0)))
        ps = np.asarray(predict(state.pos, state.vel, jnp.asarray(a))[0])  # (64, T, B, n, 2)
        dist = np.linalg.norm(ps[..., :, None, :] - ps[..., None, :, :], axis=-1).min(axis=(0, 1))
        close = (dist < R) & ~np.eye(30, dtype=bool)
        assert close.sum() > 0 and np.all(listed[close])


def test_overflow_runs_the_dense_path() -> None:
    """Too few slots for the flock: the carry reports the overflow and the control step
    runs the dense pair path, equal to the step on lists with room for every pair
    (which equal the dense arrays, above)."""
    with jax.enable_x64(True):
        pos, vel = clustered_flock(30)
        state = make_state(pos, vel, "collision")
        # The collision case of CASES_30 (its compilations are shared).
        roomy = controller("collision", 30, "list", penalty_form="exact", separation_all=False)
        tiny = dataclasses.replace(roomy, pair_slots=3)
        carry = roomy.init((), state)
        want_acc, want = step(roomy, state, carry)
        acc, got = step(tiny, state, carry)
        assert int(got.pair_count) == int(want.pair_count) > 3
        assert int(want.pair_count) <= roomy.pair_slots
        np.testing.assert_allclose(acc, want_acc, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.cost, want.cost, rtol=1e-10)
        assert float(jnp.max(jnp.abs(acc))) > 0.1
        # Three slots alone would miss pairs closer than dmin now.
        idx, mask, _ = (np.asarray(a) for a in lists(tiny, state))
        listed = np.zeros((B, 30, 30), bool)
        b, i, k = np.nonzero(mask)
        listed[b, i, idx[b, i, k]] = True
        close = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) < DMIN
        assert np.any(close & ~np.eye(30, dtype=bool) & ~listed)


def test_auto_picks_the_layout_and_refuses_what_lists_cannot_do() -> None:
    """auto: dense below sparse_from agents (the 30-agent path as before), lists from it
    on; r = inf or a term with its own dense CMPC gradient keeps CMPC dense."""
    ctrl = controller("collision", 30, "auto", separation_all=True)
    assert mpc_mod.SPARSE_FROM > 30 and ctrl.list_cutoff(30) is None
    assert ctrl.list_cutoff(mpc_mod.SPARSE_FROM) == R
    assert controller("collision", 30, "auto", separation_all=False).list_cutoff(500) == DMIN
    assert controller("basic", 30, "dense").list_cutoff(500) is None
    no_cut = controller("basic", 30, "auto", r=math.inf)
    assert no_cut.list_cutoff(500) is None
    with pytest.raises(ConfigError, match="finite pair cutoffs"):
        dataclasses.replace(no_cut, pairs="list").list_cutoff(500)

    @dataclasses.dataclass(frozen=True)
    class OwnGradient(CostTerm):
        name = "own_gradient"  # its own cmpc may read the dense pair arrays

        def value(self, pos: jax.Array, world: World, w: CostWeights) -> jax.Array:
            return jnp.zeros((), pos.dtype)

        def cmpc(self, flock: Planar, w: CostWeights) -> Part | None:
            return Part(0.0)

    own = dataclasses.replace(ctrl, terms=(*ctrl.terms, OwnGradient()))
    assert own.list_cutoff(500) is None
    unhanded = dataclasses.replace(ctrl, terms=(builtin.Separation(hand=False),))
    assert unhanded.list_cutoff(500) == 0.0  # differentiated reference: no pair arrays
    with pytest.raises(ConfigError, match="pairs"):
        dataclasses.replace(ctrl, pairs="sparse")
