"""Golden closed loops: fixed-seed runs of every controller on every paper scenario.

The metrics of each case are stored in ``tests/golden/closed_loop.json`` and must come
back within float32 round-off after any change that is not meant to change behaviour
(a refactor, a faster kernel). Regenerate them only on purpose::

    NEUROFLOCK_REGEN_GOLDEN=1 python -m pytest tests/test_golden.py -m "slow or not slow"

The default suite flies a few cases; ``-m slow`` flies all of them.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from neuroflock.api import simulate
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.learning.modelio import save_model
from test_dnc import make_model

GOLDEN = Path(__file__).parent / "golden" / "closed_loop.json"
REGEN = os.environ.get("NEUROFLOCK_REGEN_GOLDEN") == "1"
AGENTS, RUNS, TIME, SEED = 8, 2, 6.0, 11
SCENARIOS = ("basic", "collision", "obstacles", "predator", "basic3d")
CONTROLLERS = ("reynolds", "cmpc", "dmpc", "dnc")
QUICK = {("basic", "cmpc"), ("collision", "dmpc"), ("obstacles", "dnc"), ("predator", "cmpc")}
# Float32 closed loops through an optimiser: summation order may move the last bits.
RTOL, ATOL = 1e-4, 1e-5


def _cases() -> list:
    out = []
    for s in SCENARIOS:
        for c in CONTROLLERS:
            marks = () if (s, c) in QUICK else (pytest.mark.slow,)
            out.append(pytest.param(s, c, marks=marks, id=f"{s}-{c}"))
    return out


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """Untrained seeded DNN model folders, one per scenario (weights from the seed)."""
    root = tmp_path_factory.mktemp("golden-models")
    return lambda scenario: str(save_model(root / scenario, make_model("dnn", scenario)))


def _numbers(summary: dict) -> dict[str, float]:
    return {
        k: float(v)
        for k, v in sorted(summary.items())
        if isinstance(v, int | float) and not isinstance(v, bool) and k != "version"
    }


def fly(scenario: str, controller: str, model_dir) -> dict[str, float]:
    cfg = RunConfig(
        scenario=ScenarioConfig(name=scenario, agents=AGENTS, obstacles=3),
        controller=controller,
        runs=RUNS,
        time=TIME,
        seed=SEED,
        model=model_dir(scenario) if controller == "dnc" else "",
    )
    result = simulate(cfg)
    out = _numbers(result.summary())
    pos = np.asarray(result.trajectory.pos, dtype=np.float64)
    out["final_pos_sum"] = float(pos[:, -1].sum())
    out["final_pos_abs_sum"] = float(np.abs(pos[:, -1]).sum())
    return out


@pytest.mark.parametrize(("scenario", "controller"), _cases())
def test_golden_closed_loop(scenario, controller, model_dir):
    got = fly(scenario, controller, model_dir)
    key = f"{scenario}/{controller}"
    stored = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    if REGEN:
        stored[key] = got
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(stored, indent=1, sort_keys=True) + "\n")
        return
    assert key in stored, f"no golden record for {key}: regenerate on purpose"
    want = stored[key]
    assert sorted(got) == sorted(want)
    bad = {
        k: (got[k], want[k])
        for k in want
        if not (
            (math.isnan(want[k]) and math.isnan(got[k]))
            or math.isclose(got[k], want[k], rel_tol=RTOL, abs_tol=ATOL)
        )
    }
    assert not bad, f"{key} moved from its golden record: {bad}"
