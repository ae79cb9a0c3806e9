"""examples/ppo_flock.py runs end to end at a tiny size: two PPO updates, the policy file
written and read back, and the held-out evaluation through the runner."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "ppo_flock.py"


def _example():
    """The example as a module, loaded once (it registers the controller ``ppo``)."""
    if "ppo_flock" in sys.modules:
        return sys.modules["ppo_flock"]
    spec = importlib.util.spec_from_file_location("ppo_flock", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ppo_flock"] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow  # 20-60 s on 2 loaded cores: compiles (the update, then the evaluation)
def test_two_updates_write_a_policy_that_reloads(tmp_path):
    ppo = _example()
    flags = "--updates 2 --flocks 2 --agents 6 --steps 8 --minibatches 2 --epochs 1 --pool 4"
    argv = [*flags.split(), "--eval-runs", "1", "--eval-time", "3", "--out", str(tmp_path)]
    result = ppo.main(argv)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["updates"] == 2 == len(saved["history"])
    assert saved["agent_steps"] == 2 * 8 * 2 * 6
    for h in saved["history"]:
        assert all(math.isfinite(v) for v in h.values()), h
    held = saved["held_out"]
    assert held["runs"] == 1 and held["seed"] == 0 and held["agents"] == 30
    assert held["final_diameter_mean"] > 0 and 0.0 <= held["ic_rate"] <= 1.0
    assert result["held_out"] == held
    # The file holds the trained policy: the same mean actions as the one in memory.
    model, norm = ppo.load_policy(tmp_path)
    obs = jax.random.normal(jax.random.PRNGKey(0), (7, int(norm[0].shape[0])))
    trained = ppo._POLICY["model"]
    np.testing.assert_array_equal(np.asarray(model(obs)[0]), np.asarray(trained(obs)[0]))
    fresh = ppo.ActorCritic(obs.shape[-1], 2, 64, ppo.nnx.Rngs(1))
    assert not np.allclose(np.asarray(fresh(obs)[2]), np.asarray(model(obs)[2]))
