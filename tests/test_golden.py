"""Golden closed loops: fixed-seed runs of every controller on every paper scenario.

The metrics of each case are stored in ``tests/golden/closed_loop.json`` and must come
back after any change that is not meant to change behaviour (a refactor, a faster
kernel), on any x86-64 CPU. Regenerate them only on purpose::

    NEUROFLOCK_REGEN_GOLDEN=1 python -m pytest tests/test_golden.py -m "slow or not slow"

Why per-quantity tolerances: the loops are float32 and XLA's CPU code sums in an order
that depends on the vector instruction set it targets (SSE4.2, AVX2, AVX-512); 20
control steps through CMPC's 25 Adam iterations per step amplify that round-off to
1e-4..1e-2 relative in the final positions (the spread differs a lot by quantity:
counts and the initial-state-bound quantities do not move at all). A single float32
tolerance either fails on another CPU or is loose everywhere. So each quantity has its
own relative tolerance per controller in ``tests/golden/tolerances.json``: 20 times the
largest spread measured for it over that controller's cases between SSE4_2, AVX, AVX2
and the machine that recorded the earlier file, never below :data:`RTOL_FLOOR`
(``python studies/golden_spread.py`` measures and writes them). The loops stay
float32 because float32 is what users run; a float64 golden loop would check a program
nobody flies.

That a real change is still caught is tested here (:func:`test_golden_catches_a_change`:
CMPC with one iteration fewer, Reynolds with its cohesion gain moved by 1%, each must
move some quantity past its tolerance), and the study checks five such perturbations
before it writes the tolerances. The MPCs' final states are no such check on their
own (a 1% change of CMPC's omega moves the final diameter by 1.6e-3, the CPUs'
spread by 2.3e-4): the accelerations of the first control steps, before the loop
amplifies round-off, are (``first_acc_*``, ``early_acc_abs_sum``). ``.ci/run`` runs
this file a second time under ``XLA_FLAGS=--xla_cpu_max_isa=SSE4_2``.

The default suite flies a few cases; ``-m slow`` flies all of them.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from neuroflock.api import simulate
from neuroflock.core.config import RunConfig, ScenarioConfig, override
from neuroflock.learning.modelio import save_model
from test_dnc import make_model

GOLDEN = Path(__file__).parent / "golden" / "closed_loop.json"
TOLERANCES = Path(__file__).parent / "golden" / "tolerances.json"
REGEN = os.environ.get("NEUROFLOCK_REGEN_GOLDEN") == "1"
AGENTS, RUNS, TIME, SEED = 8, 2, 6.0, 11
EARLY = 3
"""Control steps summed in ``early_acc_abs_sum``."""
SCENARIOS = ("basic", "collision", "obstacles", "predator", "basic3d")
CONTROLLERS = ("reynolds", "cmpc", "dmpc", "dnc")
QUICK = {("basic", "cmpc"), ("collision", "dmpc"), ("obstacles", "dnc"), ("predator", "cmpc")}
RTOL_FLOOR = 1e-5
"""Smallest relative tolerance of any quantity (float32 round-off of one reduction)."""
ABS_FLOOR = 1e-3
"""Magnitude below which a quantity is compared absolutely (rates and SDs near 0)."""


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


def fly(
    scenario: str, controller: str, model_dir, overrides: dict[str, Any] | None = None
) -> dict[str, float]:
    """The golden numbers of one case; ``overrides`` (``section.field``) perturb it."""
    cfg = RunConfig(
        scenario=ScenarioConfig(name=scenario, agents=AGENTS, obstacles=3),
        controller=controller,
        runs=RUNS,
        time=TIME,
        seed=SEED,
        model=model_dir(scenario) if controller == "dnc" else "",
    )
    if overrides:
        cfg = override(cfg, overrides)
    result = simulate(cfg)
    out = _numbers(result.summary())
    pos = np.asarray(result.trajectory.pos, dtype=np.float64)
    out["final_pos_sum"] = float(pos[:, -1].sum())
    out["final_pos_abs_sum"] = float(np.abs(pos[:, -1]).sum())
    # The first control steps, before an optimiser's closed loop amplifies round-off:
    # where a changed MPC gain shows far above the cross-CPU spread.
    acc = np.asarray(result.trajectory.acc, dtype=np.float64)
    out["first_acc_abs_sum"] = float(np.abs(acc[:, 0]).sum())
    out["first_acc_sum"] = float(acc[:, 0].sum())
    out["early_acc_abs_sum"] = float(np.abs(acc[:, :EARLY]).sum())
    return out


def _tolerances(controller: str) -> dict[str, float]:
    """The relative tolerance of each quantity for ``controller``'s cases."""
    return json.loads(TOLERANCES.read_text())[controller]


def moved(got: dict[str, float], want: dict[str, float], tol: dict[str, float]) -> dict:
    """The quantities of ``got`` farther from ``want`` than their tolerances allow.

    Relative to the larger magnitude, or to :data:`ABS_FLOOR` near zero; a quantity
    with no tolerance on record must match exactly.
    """
    bad = {}
    for k, w in want.items():
        g = got[k]
        if math.isnan(w) and math.isnan(g):
            continue
        scale = max(abs(w), abs(g), ABS_FLOOR)
        if not abs(g - w) <= tol.get(k, 0.0) * scale:
            bad[k] = (g, w)
    return bad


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
    bad = moved(got, want, _tolerances(controller))
    assert not bad, f"{key} moved from its golden record: {bad}"


@pytest.mark.parametrize(
    ("case", "overrides"),
    [
        ("basic/cmpc", {"cmpc.iterations": 24}),
        ("basic/reynolds", {"reynolds.cohesion": 0.303}),
    ],
    ids=["cmpc-one-iteration-fewer", "reynolds-cohesion-1pct"],
)
def test_golden_catches_a_change(case, overrides, model_dir):
    """A test of the test: a small real change of behaviour fails the comparison."""
    if REGEN:
        pytest.skip("regenerating")
    scenario, controller = case.split("/")
    got = fly(scenario, controller, model_dir, overrides)
    want = json.loads(GOLDEN.read_text())[case]
    bad = moved(got, want, _tolerances(controller))
    assert bad, f"{overrides} passed the golden test of {case}"


def test_moved_reads_tolerances_per_quantity():
    want = {"a": 100.0, "b": 0.0, "c": 3.0}
    tol = {"a": 1e-3, "b": 1e-2}
    assert moved({"a": 100.09, "b": 5e-6, "c": 3.0}, want, tol) == {}
    assert set(moved({"a": 100.2, "b": 2e-5, "c": 3.0 + 1e-12}, want, tol)) == {"a", "b", "c"}
