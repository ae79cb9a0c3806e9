"""Cost terms as units: the autodiff fallback inside the analytic path, and a user term.

A built-in term built with ``hand=False`` must give the hand gradient's value and
gradient (the fallback differentiates its reference value with ``jax.vjp``); a term
written here with only a flock-level value, registered and listed in a scenario's
terms, is solved by CMPC and DMPC with ``gradient="analytic"``, and its gradient is
``jax.grad`` of the reference cost. Shapes come from ``test_mpc`` (n = 8, T = 3, B = 2).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from neuroflock.controllers import make_controller
from neuroflock.core.errors import ConfigError
from neuroflock.costs import CostTerm, CostWeights, World, get_term, register_term, term_names
from neuroflock.scenarios import get_scenario
from test_mpc import B, N, controller, make_cfg, make_state, random_x, ref_vg, step, vg


@register_term
@dataclasses.dataclass(frozen=True)
class Spacing(CostTerm):
    """Keep every pair near ``spacing`` (m): sum over pairs of (|p_ij| - spacing)^2."""

    name = "test_spacing"
    spacing: float = 3.0
    weight: float = 0.5

    def value(self, pos: jax.Array, world: World, w: CostWeights) -> jax.Array:
        diff = pos[:, None] - pos[None]
        d = jnp.sqrt(jnp.sum(diff * diff, axis=-1) + jnp.eye(pos.shape[0]))
        off = 1.0 - jnp.eye(pos.shape[0])
        return self.weight * 0.5 * jnp.sum(off * (d - self.spacing) ** 2)


def without_hand(ctrl, names: tuple[str, ...]):
    """``ctrl`` with the named built-in terms' hand gradients disabled."""
    ts = tuple(dataclasses.replace(t, hand=False) if t.name in names else t for t in ctrl.terms)
    return dataclasses.replace(ctrl, terms=ts)


@pytest.mark.parametrize(
    ("name", "scenario", "off"),
    [
        ("cmpc", "collision", ("separation", "collision")),
        ("dmpc", "collision", ("separation", "collision")),
        ("cmpc", "predator", ("predator", "cohesion")),
    ],
)
def test_fallback_equals_hand_gradient(name: str, scenario: str, off: tuple) -> None:
    """Same objective value and gradient with the terms' hand gradients or jax.vjp."""
    with jax.enable_x64(True):
        hand = controller(make_cfg(scenario, name, penalty_form="exact", separation_all=True))
        auto = without_hand(hand, off)
        assert hand != auto and [t.name for t in hand.terms] == [t.name for t in auto.terms]
        state = make_state(scenario)
        x = random_x(2)
        f, g = vg(hand, x, state)
        fa, ga = vg(auto, x, state)
        np.testing.assert_allclose(fa, f, rtol=1e-10)
        np.testing.assert_allclose(ga, g, rtol=1e-8, atol=1e-10 * float(jnp.max(jnp.abs(g))))
        assert float(jnp.max(jnp.abs(g))) > 1.0  # the penalties are active


@pytest.fixture(scope="module")
def user_scenario():
    """The collision scenario with the test's spacing term added."""
    names = ("cohesion", "test_spacing", "collision")
    return dataclasses.replace(get_scenario("collision"), terms=names)


@pytest.mark.parametrize("name", ["cmpc", "dmpc"])
def test_user_term_solved_with_analytic_gradient(user_scenario, name: str) -> None:
    """A value-only term: the analytic path's gradient is jax.grad of the reference cost,
    the term changes the objective, and a control step runs and lowers the cost."""
    with jax.enable_x64(True):
        cfg = make_cfg("collision", name, separation_all=False)
        ctrl = make_controller(cfg, user_scenario)[0]
        plain = controller(cfg)
        assert ctrl.gradient == "analytic"
        assert [t.name for t in ctrl.terms] == ["cohesion", "test_spacing", "collision"]
        state = make_state("collision")
        x = random_x(2)
        f, g = vg(ctrl, x, state)
        fr, gr = ref_vg(ctrl, x, state)
        np.testing.assert_allclose(f, fr, rtol=1e-10)
        np.testing.assert_allclose(g, gr, rtol=1e-8, atol=1e-10 * float(jnp.max(jnp.abs(gr))))
        # The term is really in the objective.
        assert np.all(np.asarray(f) > np.asarray(vg(plain, x, state)[0]) + 1e-3)
        acc, carry = step(ctrl, state, ctrl.init((), state))
        assert acc.shape == (B, N, 2) and np.all(np.isfinite(np.asarray(acc)))
        f0 = vg(ctrl, jnp.zeros_like(x), state)[0]
        assert np.all(np.asarray(carry.cost) <= np.asarray(f0))


def test_registry() -> None:
    assert {"cohesion", "separation", "collision", "obstacle", "predator", "target"} <= set(
        term_names()
    )
    assert "test_spacing" in term_names()
    register_term(Spacing())  # the same term again: a no-op
    with pytest.raises(ValueError, match="registered twice"):
        register_term(Spacing(spacing=1.0))
    with pytest.raises(ConfigError, match="unknown cost term 'nope'"):
        get_term("nope")
    bad = dataclasses.replace(get_scenario("basic"), terms=("cohesion", "nope"))
    with pytest.raises(ConfigError, match=r"known: .*cohesion"):
        make_controller(make_cfg("basic", "cmpc"), bad)
