"""The HTML report: numbers recomputed from stored trajectories, rendered by Chromium."""

from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np
import pytest

from neuroflock.api import trajectory_metrics
from neuroflock.core.config import RunConfig, ScenarioConfig, from_dict
from neuroflock.core.io import load_trajectory
from neuroflock.workflows.evaluate import evaluate, parse_controllers
from neuroflock.workflows.report import claims, load_evaluation, write_report


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    cfg = RunConfig(scenario=ScenarioConfig(name="basic", agents=8), runs=2, time=3.0, seed=21)
    ev = evaluate(cfg, parse_controllers("reynolds"), root / "basic", animate_run=0)
    return write_report(root, {"basic": ev.out}, profile="test"), ev


def test_report_cell_is_recomputed_from_trajectories(report):
    index, ev = report
    traj, config = load_trajectory(ev.out / "reynolds" / "trajectories.npz")
    d = trajectory_metrics(traj, from_dict(RunConfig, config)).summary()["final_diameter_mean"]
    # Independent recomputation in plain NumPy.
    final = traj.pos[:, -1]
    brute = np.linalg.norm(final[:, :, None] - final[:, None], axis=-1).max(axis=(1, 2)).mean()
    assert d == pytest.approx(brute, rel=1e-9)
    page = index.read_text()
    assert f"<td>{d:.4f}</td>" in page
    assert "Table I" in page and "Fig. 3" in page and "data:image/gif;base64," in page


def test_claims_pass_and_fail():
    row = {"final_diameter_mean": 22.0, "final_vc_mean": 0.03, "ic_count": 0, "min_distance": 2.5}
    evals = {
        "basic": {
            "rows": {"cmpc": row, "dnc-basic-dnn": {**row, "final_diameter_mean": 25.0}},
            "stats": {},
        }
    }
    (c,) = claims(evals)
    assert not c.passed and "13.6%" in c.detail
    evals["basic"]["rows"]["dnc-basic-dnn"]["final_diameter_mean"] = 23.0
    assert claims(evals)[0].passed


def test_fig5_claim_and_section(tmp_path, report):
    import json

    _, ev = report
    table = {
        "cmpc": {"mean_abs_delta_d": 0.5, "mean_abs_delta_vc": 0.01},
        "dnc-basic3d-dnn": {"mean_abs_delta_d": 0.2, "mean_abs_delta_vc": 0.004},
    }
    for t in table.values():
        t.update(final_diameter_point=14.0, final_diameter_quad=14.1, ic_count_point=0)
        t["ic_count_quad"] = 0
    fig5 = tmp_path / "fig5"
    fig5.mkdir()
    (fig5 / "fig5.json").write_text(json.dumps({"table": table}))
    index = write_report(tmp_path, {"basic": ev.out, "fig5": fig5}, profile="test")
    page = index.read_text()
    assert "Fig. 5" in page and "<td>0.2000</td>" in page and "missing: fig5.png" in page
    assert '<span class="pass">PASS</span> Fig. 5: dnc-basic3d-dnn' in page
    table["dnc-basic3d-dnn"]["mean_abs_delta_vc"] = 0.02
    (fig5 / "fig5.json").write_text(json.dumps({"table": table}))
    page = write_report(tmp_path, {"basic": ev.out, "fig5": fig5}, profile="test").read_text()
    assert '<span class="fail">FAIL</span> Fig. 5' in page


def _chromium() -> str | None:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None and os.environ.get("CI", "").lower() == "true":
        pytest.fail("chromium is required under CI (apt-get install chromium)")
    return found


def test_chromium_renders_report(report, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("chromium not installed")
    index, _ = report
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            exe,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={shot}",
            "--window-size=1000,1400",
            index.as_uri(),
        ],
        capture_output=True,
        timeout=120,
        check=False,
    )
    from PIL import Image

    with Image.open(shot) as im:
        px = np.asarray(im.convert("L"), dtype=float)
    assert px.std() > 5.0  # not blank: text, tables and figures
    assert (px < 100).mean() > 0.005  # some dark pixels (text)
    assert load_evaluation(report[1].out)["rows"]["reynolds"]["runs"] == 2


def test_seeded_models_get_their_across_seed_mean_and_sd():
    """Rows NAME-s0, NAME-s1, ... make one row of mean and SD over the seeds; a single
    seed or an unseeded label makes none."""
    from neuroflock.workflows.report import _seed_table, seed_groups

    def row(d, vc):
        return {
            "final_diameter_mean": d,
            "final_vc_mean": vc,
            "ic_rate": 0.0,
            "components_final_mean": 1.0,
        }

    rows = {
        "cmpc": row(22.0, 0.03),
        "dnc-basic-dnn-s0": row(23.0, 0.01),
        "dnc-basic-dnn-s1": row(24.0, 0.02),
        "dnc-basic-dnn-s2": row(25.0, 0.03),
        "dnc-basic-lstm-s0": row(26.0, 0.02),
    }
    groups = seed_groups(rows)
    assert list(groups) == ["dnc-basic-dnn"] and len(groups["dnc-basic-dnn"]) == 3
    html_ = _seed_table("Table I", {"rows": rows})
    assert "dnc-basic-dnn" in html_ and "24.0000" in html_ and "1.0000" in html_  # mean, SD
    assert "lstm" not in html_ and _seed_table("T", {"rows": {"cmpc": rows["cmpc"]}}) == ""
