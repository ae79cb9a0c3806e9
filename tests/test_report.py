"""The HTML report: numbers recomputed from stored trajectories, rendered by Chromium."""

from __future__ import annotations

import html as htmllib
import json
import math
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from neuroflock.api import trajectory_metrics
from neuroflock.core.config import RunConfig, ScenarioConfig, from_dict
from neuroflock.core.io import load_trajectory
from neuroflock.workflows.evaluate import evaluate, parse_controllers
from neuroflock.workflows.report.claims import claims, load_evaluation, paper_name
from neuroflock.workflows.report.page import ReportExtras, write_report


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
    # An older fig5.json has no intervals: the line says so instead of inventing one.
    assert "not recorded" in _claim_lines(page)[0]
    table["dnc-basic3d-dnn"]["mean_abs_delta_vc"] = 0.02
    for t, ci in ((table["cmpc"], (0.4, 0.6)), (table["dnc-basic3d-dnn"], (0.15, 0.25))):
        t.update(runs=20, mean_abs_delta_d_ci95=list(ci), mean_abs_delta_vc_ci95=[0.001, 0.03])
    # Intervals without a corrected estimate are the old percentile intervals of the
    # biased plug-in: not shown.
    (fig5 / "fig5.json").write_text(json.dumps({"table": table}))
    page = write_report(tmp_path, {"basic": ev.out, "fig5": fig5}, profile="test").read_text()
    assert "not recorded" in _claim_lines(page)[0] and "[0.1500, 0.2500]" not in page
    for t in table.values():
        t.update(
            mean_abs_delta_d_corrected=t["mean_abs_delta_d"],
            mean_abs_delta_vc_corrected=t["mean_abs_delta_vc"],
        )
    (fig5 / "fig5.json").write_text(json.dumps({"table": table}))
    page = write_report(tmp_path, {"basic": ev.out, "fig5": fig5}, profile="test").read_text()
    assert '<span class="fail">FAIL</span> Fig. 5' in page
    (line,) = _claim_lines(page)
    assert "[0.1500, 0.2500] vs CMPC [0.4000, 0.6000]" in line and "n = 20 runs" in line
    # Overlapping VC intervals: the FAIL could flip with more runs.
    assert "Not settled" in line


# --- a small synthetic evaluation: every feature of the page, no simulation ------------


def _row(label: str, scenario: str, d: float, d_sd: float, vc: float, vc_sd: float, **kw):
    runs, steps = kw.pop("runs", 10), kw.pop("steps", 200)
    row = {
        "scenario": scenario,
        "controller": label,
        "agents": 30,
        "runs": runs,
        "time": 60.0,
        "control_steps": steps,
        "seed": 0,
        "final_diameter_mean": d,
        "final_diameter_sd": d_sd,
        "final_vc_mean": vc,
        "final_vc_sd": vc_sd,
        "min_distance": 2.3,
        "min_obstacle_distance": None,
        "min_predator_distance": None,
        "components_final_mean": 1.0,
        "components_final_sd": 0.0,
        "step_ms": 1.25,
    }
    for kind in ("ic", "oc", "pc"):
        row[f"{kind}_count"] = kw.pop(kind, 0)
        row[f"{kind}_rate"] = row[f"{kind}_count"] / (runs * steps)
    row.update(kw)
    return row


def _png(path: Path, color: tuple[int, int, int]) -> None:
    from PIL import Image

    Image.new("RGB", (320, 120), color).save(path)


def _gif(path: Path, color: tuple[int, int, int]) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [Image.new("RGB", (60, 60), color), Image.new("RGB", (60, 60), (0, 0, 0))]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=100, loop=0)


def _evaluation(folder: Path, rows: dict, paired: dict, models: dict, gifs: dict) -> Path:
    folder.mkdir(parents=True)
    (folder / "evaluation.json").write_text(
        json.dumps({"rows": rows, "stats": {"means": {}, "paired": paired}})
    )
    for label in rows:
        (folder / label).mkdir()
        model = f'model = "{models[label]}"\n' if label in models else ""
        (folder / label / "config.toml").write_text(f'controller = "x"\nfirst_run = 0\n{model}')
    for label, color in gifs.items():
        _gif(folder / label / "animation.gif", color)
    _png(folder / "fig3_curves.png", (200, 220, 240))
    return folder


PAIRED_D = {"mean": -3.0, "sd": 0.9, "runs": 10}
"""cmpc - dnc-basic-dnn final diameters over the 10 paired runs."""


def _synthetic(root: Path, *, animate: bool = True) -> dict[str, Path]:
    """basic (CMPC, a fragmented DNC, Reynolds), collision (DMPC, a DNC without model
    folder), obstacles and obstacles_m10 (DMPC, a shipped DNC)."""
    old = root / "models" / "basic-dnn" / "model"
    old.mkdir(parents=True)
    # A model.json of older code: no provenance.
    (old / "model.json").write_text(
        json.dumps(
            {
                "data": {"path": "runs/data/basic"},
                "training": {"seed": 3, "epochs": 42},
                "dagger": [{}, {}, {}],
            }
        )
    )
    ship = root / "elsewhere" / "obstacles-dnn"
    ship.mkdir(parents=True)
    prov = {
        "command": "neuroflock train --data runs/data/obstacles",
        "data_seed": 1,
        "training_seeds": [0, 1],
        "dataset_fingerprint": "f1ngerpr1nt",
        "git_commit": "abc1234",
        "training_wall_seconds": 600.0,
        "shipped_as": "obstacles-dnn",
    }
    (ship / "model.json").write_text(json.dumps({"provenance": prov}))
    basic = _evaluation(
        root / "eval" / "basic",
        {
            "cmpc": _row("cmpc", "basic", 22.0, 1.0, 0.03, 0.01),
            "dnc-basic-dnn": _row(
                "dnc-basic-dnn", "basic", 25.0, 2.0, 0.02, 0.01, components_final_mean=1.3
            ),
            "reynolds": _row("reynolds", "basic", 30.0, 3.0, 0.05, 0.02),
        },
        {
            "cmpc - dnc-basic-dnn": {
                "final_diameter": PAIRED_D,
                "final_vc": {"mean": 0.01, "sd": 0.005, "runs": 10},
            }
        },
        {"dnc-basic-dnn": old},
        {"cmpc": (255, 0, 0), "dnc-basic-dnn": (0, 0, 255)} if animate else {},
    )
    m10 = _evaluation(
        root / "eval" / "obstacles_m10",
        {
            "dmpc": _row("dmpc", "obstacles", 40.0, 5.0, 0.2, 0.1, ic=5, oc=40),
            "dnc-obstacles-dnn": _row(
                "dnc-obstacles-dnn",
                "obstacles",
                30.0,
                4.0,
                0.1,
                0.05,
                ic=3,
                oc=20,
                min_distance=1.7,
                min_obstacle_distance=0.9,
            ),
        },
        {},
        {"dnc-obstacles-dnn": ship},
        {},
    )
    collision = _evaluation(
        root / "eval" / "collision",
        {
            "dmpc": _row("dmpc", "collision", 60.0, 30.0, 0.25, 0.2, ic=2),
            "dnc-collision-dnn": _row("dnc-collision-dnn", "collision", 22.0, 2.0, 0.15, 0.02),
        },
        {
            "dmpc - dnc-collision-dnn": {
                "final_diameter": {"mean": 38.0, "sd": 30.0, "runs": 10},
                "final_vc": {"mean": 0.1, "sd": 0.2, "runs": 10},
            }
        },
        {},  # no model folder anywhere: the header must say so
        {},
    )
    obstacles = _evaluation(
        root / "eval" / "obstacles",
        {
            "dmpc": _row("dmpc", "obstacles", 40.0, 5.0, 0.2, 0.1, oc=40),
            "dnc-obstacles-dnn": _row(
                "dnc-obstacles-dnn", "obstacles", 30.0, 4.0, 0.1, 0.05, oc=20
            ),
        },
        {},
        {"dnc-obstacles-dnn": ship},
        {},
    )
    return {"basic": basic, "collision": collision, "obstacles": obstacles, "obstacles_m10": m10}


QUICK_NOTE = "A model trained in this run is not expected to meet the paper's claims."
"""A stand-in for the quick profile's description (reproduce reads the real one)."""


@pytest.fixture()
def synthetic(tmp_path) -> tuple[Path, str]:
    index = write_report(
        tmp_path, _synthetic(tmp_path), profile="quick", extras=ReportExtras(description=QUICK_NOTE)
    )
    return index, index.read_text()


class _Outline(HTMLParser):
    """Headings in order, and every section or heading left without content."""

    HEADINGS = ("h1", "h2", "h3", "h4")
    CONTENT = ("img", "table", "ul", "p", "div", "figure")

    def __init__(self) -> None:
        super().__init__()
        self.headings: list[str] = []
        self.empty: list[str] = []
        self._sections: list[list] = []  # [name, has content]
        self._open: list[list] = []  # [level, text, has content]
        self._in_heading: list | None = None

    def _content(self) -> None:
        for s in self._sections:
            s[1] = True
        for h in self._open:
            h[2] = True

    def _close(self, level: int) -> None:
        while self._open and self._open[-1][0] >= level:
            lvl, text, ok = self._open.pop()
            if not ok:
                self.empty.append(f"h{lvl} {text}")

    def handle_starttag(self, tag, attrs):
        if tag in ("section", "header"):
            self._sections.append([dict(attrs).get("id", tag), False])
        elif tag in self.HEADINGS:
            self._close(int(tag[1]))
            self._in_heading = [int(tag[1]), "", False]
        elif tag in self.CONTENT and self._in_heading is None:
            self._content()

    def handle_endtag(self, tag):
        if tag in self.HEADINGS and self._in_heading is not None:
            self.headings.append(self._in_heading[1].strip())
            self._open.append(self._in_heading)
            self._in_heading = None
        elif tag in ("section", "header"):
            self._close(1)
            name, ok = self._sections.pop()
            if not ok:
                self.empty.append(f"section {name}")

    def handle_data(self, data):
        if self._in_heading is not None:
            self._in_heading[1] += data
        elif data.strip() and self._sections:
            self._content()


def _outline(page: str) -> _Outline:
    o = _Outline()
    o.feed(page)
    o.close()
    return o


def _claim_lines(page: str) -> list[str]:
    return [htmllib.unescape(m) for m in re.findall(r'<li class="claim">(.*?)</li>', page)]


NUMBER = re.compile(r"[+-]?\d+(?:\.\d+)?%?")


def _cited_numbers(page: str) -> list[str]:
    """The numbers of every claim line's evidence, interval and sample size."""
    spans = re.findall(r'<span class="(?:evidence|interval|n)">(.*?)</span>', page)
    return [tok for s in spans for tok in NUMBER.findall(htmllib.unescape(s))]


def _table_numbers(page: str) -> set[str]:
    text = " ".join(re.sub(r"<[^>]+>", " ", t) for t in re.findall(r"<table.*?</table>", page))
    return set(NUMBER.findall(htmllib.unescape(text)))


def test_header_says_profile_models_origin_runs_and_verdicts(synthetic):
    _, page = synthetic
    header = htmllib.unescape(re.search(r"<header.*?</header>", page, re.S).group(0))
    assert page.index("<header") < page.index('<section id="claims"')
    assert "quick profile" in header
    assert QUICK_NOTE in header  # the profile's own description, as given
    models = re.findall(r"<tr><td>(dnc-[^<]+)</td>(.*?)</tr>", header)
    by_label = {label: re.sub(r"<[^>]+>", " ", rest) for label, rest in models}
    assert set(by_label) == {"dnc-basic-dnn", "dnc-collision-dnn", "dnc-obstacles-dnn"}
    old, shipped = by_label["dnc-basic-dnn"], by_label["dnc-obstacles-dnn"]
    assert "model.json not found" in by_label["dnc-collision-dnn"]
    assert "obstacles, obstacles_m10" in shipped  # evaluated in both
    assert "trained in this run" in old and "shipped" not in old
    for text in ("data.path: runs/data/basic", "training.seed: 3", "training.epochs: 42"):
        assert text in old
    assert "DAgger rounds: 3" in old and "not recorded" in old
    assert "shipped with the package as obstacles-dnn" in shipped
    for text in ("git commit: abc1234", "data seed: 1", "training seeds: 0, 1", "10.0 min"):
        assert text in shipped
    assert "neuroflock train --data runs/data/obstacles" in shipped
    # Runs and seeds per evaluation: 10 runs of seed 0, run indices 0-9.
    row = re.search(r"<tr><td>basic</td>(.*?)</tr>", header).group(1)
    cells = re.findall(r"<td>(.*?)</td>", row)
    assert cells == ["basic", "30", "cmpc, dnc-basic-dnn, reynolds", "10", "0", "0-9", "200"]
    assert (
        "PASS</span>: our point estimates meet" in header and "FAIL</span>: they do not" in header
    )
    # Table II, zero IC at 30 agents and OC below DMPC pass; Table II's VC interval
    # reaches across zero and the OC intervals overlap.
    # (and the same DNC against the paper's DMPC figures, a settled PASS).
    assert "<strong>4 of 6 claims PASS</strong> (2 not settled at this sample size)" in header


def test_shipped_argument_marks_a_model_shipped(tmp_path):
    page = write_report(
        tmp_path,
        _synthetic(tmp_path),
        profile="paper",
        extras=ReportExtras(shipped={"basic-dnn": "basic-dnn"}),
    ).read_text()
    row = re.search(r"<tr><td>dnc-basic-dnn</td>(.*?)</tr>", page).group(1)
    assert "shipped with the package as basic-dnn" in row and "trained in this run" not in row


def _model_rows(page: str) -> dict[str, str]:
    header = htmllib.unescape(re.search(r"<header.*?</header>", page, re.S).group(0))
    rows = re.findall(r"<tr><td>(dnc-[^<]+)</td>(.*?)</tr>", header)
    return {label: re.sub(r"<[^>]+>", " ", rest) for label, rest in rows}


def test_header_origin_is_checked_not_assumed(tmp_path):
    """The 3D model of Fig. 5 is found from what the folder records and shows as
    shipped; a model outside the report's folder is not 'trained in this run'; a
    damaged model.json is 'unreadable', not 'not found', and its origin unknown."""
    folders = _synthetic(tmp_path)
    # Fig. 5 of a shipped 3D model kept outside the report's folder (no config.toml per
    # controller there): reproduce's stage.json names it.
    ship3d = tmp_path.parent / f"{tmp_path.name}-pkg" / "basic3d-dnn"
    ship3d.mkdir(parents=True)
    (ship3d / "model.json").write_text(json.dumps({"provenance": {"shipped_as": "basic3d-dnn"}}))
    fig5 = tmp_path / "eval" / "fig5"
    fig5.mkdir()
    entry = {
        "mean_abs_delta_d": 0.1,
        "mean_abs_delta_vc": 0.01,
        "final_diameter_point": 14.0,
        "final_diameter_quad": 14.1,
        "ic_count_point": 0,
        "ic_count_quad": 0,
    }
    table = {"cmpc": entry, "dnc-basic3d-dnn": entry}
    (fig5 / "fig5.json").write_text(json.dumps({"table": table}))
    spec = {"spec": {"controllers": ["cmpc", f"dnc:{ship3d}"], "config": {}}}
    (fig5 / "stage.json").write_text(json.dumps(spec))
    # The collision DNN: a readable model.json outside the report's folder, not shipped.
    other = tmp_path.parent / f"{tmp_path.name}-other" / "collision-dnn"
    other.mkdir(parents=True)
    (other / "model.json").write_text(json.dumps({"provenance": {"command": "x"}}))
    rows = _model_rows(
        write_report(
            tmp_path,
            {**folders, "fig5": fig5},
            profile="t",
            extras=ReportExtras(models={"collision-dnn": other}),
        ).read_text()
    )
    assert "shipped with the package as basic3d-dnn" in rows["dnc-basic3d-dnn"]
    assert "not found" not in rows["dnc-basic3d-dnn"]
    col = rows["dnc-collision-dnn"]
    assert "neither shipped nor trained in this run" in col and str(other) in col
    # The same model in the report's folder, its model.json damaged.
    mine = tmp_path / "models" / "collision-dnn" / "model"
    mine.mkdir(parents=True)
    (mine / "model.json").write_text('{"provenance": ')
    rows = _model_rows(write_report(tmp_path, folders, profile="t").read_text())
    col = rows["dnc-collision-dnn"]
    assert "model.json unreadable (JSONDecodeError" in col and "not found" not in col
    assert "origin unknown" in col and "trained in this run" not in col
    # Not found at all (the synthetic collision DNN without a folder): origin unknown.
    shutil.rmtree(tmp_path / "models" / "collision-dnn")
    col = _model_rows(write_report(tmp_path, folders, profile="t").read_text())["dnc-collision-dnn"]
    assert "model.json not found" in col and "origin unknown" in col


def test_header_says_why_a_model_has_no_dataset_fingerprint(tmp_path):
    folders = _synthetic(tmp_path)
    meta = tmp_path / "elsewhere" / "obstacles-dnn" / "model.json"
    doc = json.loads(meta.read_text())
    doc["provenance"].update(dataset_fingerprint=None, dataset_fingerprint_error="OSError: x")
    meta.write_text(json.dumps(doc))
    row = _model_rows(write_report(tmp_path, folders, profile="t").read_text())
    assert (
        "dataset fingerprint: none (the dataset could not be fingerprinted: OSError: x)"
        in (row["dnc-obstacles-dnn"])
    )


def _chain(root: Path, **row) -> Path:
    """A chain-check evaluation of ``root/models/chain-basic-dnn`` (model.json with a
    first fit's history and two DAgger rounds)."""
    model = root / "models" / "chain-basic-dnn" / "model"
    model.mkdir(parents=True)
    meta = {
        "history": [[1, 9.9, 12.6, 1.0], [2, 9.6, 12.4, 1.0], [3, 9.7, 12.5, 1.0]],
        "dagger": [{"round": 1, "on_policy_mse": 0.87}, {"round": 2, "on_policy_mse": 0.35}],
    }
    (model / "model.json").write_text(json.dumps(meta))
    label = "dnc-chain-basic-dnn"
    return _evaluation(
        root / "eval" / "chain",
        {label: _row(label, "basic", 0.0, 1.0, 0.02, 0.01, **row)},
        {},
        {label: model},
        {},
    )


def test_chain_check_states_what_it_proves(tmp_path):
    """A broken chain flock is said to be one (no flight figure reads as a product
    claim); one that flocks is said to; the loss drop is read from model.json."""
    folders = _synthetic(tmp_path)
    broken = _chain(tmp_path, final_diameter_mean=60.7, ic=3101, components_final_mean=4.7)
    page = write_report(
        tmp_path, folders, profile="quick", extras=ReportExtras(chain=broken)
    ).read_text()
    section = htmllib.unescape(re.search(r'<section id="chain">.*?</section>', page).group(0))
    assert "not a quality claim" in section
    assert "NO</span> It does not flock on 10 runs" in section and "3101 colliding" in section
    assert "YES</span> The chain ran end to end" in section
    assert "YES</span> Its training loss fell" in section and "0.87 in round 1 -> 0.35" in section
    # The chain's verdicts are no claims of the paper: the count is unchanged.
    assert "<strong>4 of 6 claims PASS</strong>" in page
    shutil.rmtree(tmp_path / "eval" / "chain")
    shutil.rmtree(tmp_path / "models" / "chain-basic-dnn")
    good = _chain(tmp_path, final_diameter_mean=25.4, ic=0, components_final_mean=1.0)
    page = write_report(
        tmp_path, folders, profile="quick", extras=ReportExtras(chain=good)
    ).read_text()
    section = htmllib.unescape(re.search(r'<section id="chain">.*?</section>', page).group(0))
    assert "YES</span> It flocks on 10 runs" in section and "0 colliding states" in section


def test_dmpc_claims_say_which_dmpc_and_give_the_papers_beside(tmp_path):
    """Our DMPC holds the flock (D 22.6, no collision) where the paper's fragmented
    (D 61.74): a DNC's FAIL against ours is labelled as such, and a claim against the
    paper's printed DMPC figures stands beside it."""
    folders = _synthetic(tmp_path)
    col = folders["collision"]
    ev = json.loads((col / "evaluation.json").read_text())
    ev["rows"]["dmpc"] = _row("dmpc", "collision", 22.6, 0.4, 0.025, 0.01)
    ev["rows"]["dnc-collision-dnn"] = _row("dnc-collision-dnn", "collision", 23.65, 1.0, 0.03, 0.01)
    ev["stats"]["paired"] = {}
    (col / "evaluation.json").write_text(json.dumps(ev))
    (col / "dmpc" / "config.toml").write_text(
        'controller = "dmpc"\nfirst_run = 0\n[dmpc]\nneighbors = 5\nsensing_radius = 10.0\n'
        "omega = 150.0\n"
    )
    page = write_report(tmp_path, folders, profile="t").read_text()
    lines = _claim_lines(page)
    ours = next(c for c in lines if "beats our DMPC" in c)
    assert "FAIL" in ours and "every agent within 10, the 5 nearest always" in ours
    assert "the paper's DMPC fragmented" in ours
    theirs = next(c for c in lines if "beats the paper's DMPC figures" in c)
    assert "PASS" in theirs and "vs the paper's DMPC 61.7392" in theirs and "n = 10" in theirs
    # Every line that names DMPC says whose.
    for c in lines:
        for m in re.finditer(r"DMPC", c):
            before = c[max(0, m.start() - 8) : m.start()]
            assert before.endswith(("our ", "paper's ")), c
    block = htmllib.unescape(re.search(r"<h3>Which DMPC.*?</table>", page, re.S).group(0))
    assert "ours (dmpc, this run)" in block and "61.7392" in block and "34.8767" in block
    assert "fragmented (the paper's text)" in block and "150.0000" in block


def test_claim_lines_give_n_and_a_95_interval(synthetic):
    from scipy.stats import t

    _, page = synthetic
    lines = _claim_lines(page)
    table_i = next(c for c in lines if "Table I: dnc-basic-dnn" in c)
    # The paired difference dnc - cmpc = +3.0 with SD 0.9 (ddof 0) over 10 runs, relative
    # to CMPC's 22.0: an independent t interval.
    half = t.ppf(0.975, 9) * PAIRED_D["sd"] * math.sqrt(10 / 9) / math.sqrt(10)
    lo, hi = (3.0 - half) / 22.0, (3.0 + half) / 22.0
    assert f"difference [{100 * lo:+.1f}%, {100 * hi:+.1f}%] (paired t)" in table_i
    assert "n = 10 runs per controller, paired" in table_i
    assert "FAIL" in table_i and "Not settled" not in table_i  # interval wholly above 10%
    ic = next(c for c in lines if "dnc-obstacles-dnn has zero inter-agent" in c)
    # Wilson for 3 collisions in 2000 states, computed here from its formula.
    z, n, p = 1.959963984540054, 2000, 3 / 2000
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    w = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert f"IC rate 0.15% [{100 * (centre - w):.2f}%, {100 * (centre + w):.2f}%]" in ic
    assert "n = 2000 states" in ic and "FAIL" in ic
    table_ii = next(c for c in lines if "Table II: dnc-collision-dnn beats our" in c)
    assert "PASS" in table_ii and "VC difference [" in table_ii and "Not settled" in table_ii
    oc = next(c for c in lines if "OC rate below our DMPC" in c)
    assert "1.00% vs our DMPC 2.00% (the paper's DMPC: 1.70%)" in oc and "n = 2000 states" in oc


def test_a_verdict_whose_interval_crosses_the_threshold_is_not_settled(tmp_path):
    evals = _synthetic(tmp_path)
    doc = json.loads((evals["basic"] / "evaluation.json").read_text())
    # Same +13.6% point estimate, but spread enough to reach below 10%.
    doc["stats"]["paired"]["cmpc - dnc-basic-dnn"]["final_diameter"]["sd"] = 6.0
    (evals["basic"] / "evaluation.json").write_text(json.dumps(doc))
    page = write_report(tmp_path, evals, profile="quick").read_text()
    (line,) = [c for c in _claim_lines(page) if "Table I: " in c]
    assert "FAIL" in line and "Not settled" in line


def test_every_number_a_claim_cites_is_in_a_table(synthetic):
    _, page = synthetic
    cited = _cited_numbers(page)
    assert len(cited) >= 15  # the claims do cite numbers
    in_tables = _table_numbers(page)
    missing = [n for n in cited if n not in in_tables]
    assert not missing, missing
    # The 10-obstacle IC rate in particular (it used to appear only in its claim).
    m10 = re.search(r"<h3>Generalisation: collisions, 10 obstacles</h3>(<table.*?</table>)", page)
    assert m10 and "0.15% [" in m10.group(1)


def test_fragmented_flock_is_flagged_in_its_row(synthetic):
    _, page = synthetic
    table_i = re.search(r"<h3>Table I: basic flocking</h3><table>(.*?)</table>", page).group(1)
    rows = dict(re.findall(r"<tr><td>([\w-]+)</td>(.*?)</tr>", table_i))
    assert "fragmented" in rows["dnc-basic-dnn"] and "1.3000" in rows["dnc-basic-dnn"]
    assert "fragmented" not in rows["cmpc"] and "fragmented" not in rows["reynolds"]


def test_no_empty_section_no_repeated_heading_no_empty_cells(synthetic):
    _, page = synthetic
    outline = _outline(page)
    assert not outline.empty
    assert len(outline.headings) == len(set(outline.headings)), outline.headings
    assert page.count("<h3>Table III: collisions</h3>") == 1
    assert "PC (agent-predator)" not in page  # no predator evaluation: no empty columns
    for bad in ("- &plusmn; -", "- ± -", "- +- -", "[-, -]", "<td></td>"):
        assert bad not in page
    # The checker itself sees an empty heading and a repeat.
    broken = _outline("<section id='x'><h2>A</h2><h3>B</h3><h3>B</h3><p>c</p></section>")
    assert broken.empty == ["h3 B"] and broken.headings == ["A", "B", "B"]


def test_one_animation_per_evaluation_and_none_without(tmp_path, synthetic):
    _, page = synthetic
    gifs = re.findall(r'src="data:image/gif;base64,([^"]+)"', page)
    assert len(gifs) == 1  # basic has two GIFs, obstacles_m10 none: one on the page
    import base64

    dnc = tmp_path / "eval" / "basic" / "dnc-basic-dnn" / "animation.gif"
    assert base64.b64decode(gifs[0]) == dnc.read_bytes()  # the DNC's, not CMPC's
    assert "<h3>basic: dnc-basic-dnn, run 0</h3>" in page
    plain = tmp_path / "plain"
    page = write_report(plain, _synthetic(plain, animate=False), profile="quick").read_text()
    assert "Animations" not in page and "data:image/gif" not in page
    assert not _outline(page).empty


def test_fig3_band_never_reaches_zero_on_the_log_axis():
    from matplotlib.collections import PolyCollection

    from neuroflock.workflows.evaluate import curves_plot

    rng = np.random.default_rng(0)
    steps = 50
    vc = np.abs(rng.normal(0.05, 0.2, size=(8, steps)))  # mean - SD < 0 at most steps
    vc[0, 10:20] = 0.0
    diam = 20 + rng.normal(0, 1, size=(8, steps))
    curves = {
        "time": np.arange(steps) * 0.3,
        "diameter": diam,
        "diameter_mean": diam.mean(0),
        "diameter_sd": diam.std(0),
        "vc": vc,
        "vc_mean": vc.mean(0),
        "vc_sd": vc.std(0),
    }
    assert (curves["vc_mean"] - curves["vc_sd"] <= 0).any()
    fig = curves_plot({"x": SimpleNamespace(metrics=SimpleNamespace(curves=curves))})
    ax_vc = fig.axes[1]
    bands = [c for c in ax_vc.collections if isinstance(c, PolyCollection)]
    assert bands and ax_vc.get_yscale() == "log"
    ys = np.concatenate([p.vertices[:, 1] for c in bands for p in c.get_paths()])
    assert np.isfinite(ys).all() and (ys > 0).all()


def test_fig5_axes_are_labelled_and_its_interval_covers_the_estimate():
    from neuroflock.workflows.compare_plants import PlantComparison, fig5_plot, mean_abs_estimate

    t = np.arange(5.0)
    comp = PlantComparison(t, {"cmpc": t * 0.1}, {"cmpc": t * 0.01}, {})
    fig = fig5_plot(comp)
    assert all(ax.get_ylabel() for ax in fig.axes) and len(fig.axes) == 2
    per_run = np.random.default_rng(1).normal(0.5, 0.2, size=(20, 30))
    est, lo, hi = mean_abs_estimate(per_run)
    plug_in = np.abs(per_run.mean(axis=0)).mean()
    # Far from zero the absolute value adds no bias: the estimate is the plug-in's.
    assert lo < est < hi and hi - lo < 0.3 and est == pytest.approx(plug_in, abs=0.01)


def test_fig5_estimate_near_zero_is_bias_corrected_and_inside_its_interval(tmp_path, report):
    """Noise around a zero difference: the plug-in mean |Delta| is biased upward and
    the percentile interval of its replicates (the old one) lay wholly above it."""
    from neuroflock.workflows.compare_plants import _corrected

    rng = np.random.default_rng(3)
    per_run = rng.normal(0.0, 1.0, size=(20, 40))
    plug_in = float(np.abs(per_run.mean(axis=0)).mean())
    entry = _corrected("mean_abs_delta_d", per_run)
    est, (lo, hi) = entry["mean_abs_delta_d_corrected"], entry["mean_abs_delta_d_ci95"]
    assert lo <= est <= hi and est < plug_in
    # The page shows the corrected estimate beside its interval, and the plug-in too.
    _, ev = report
    table = {}
    for label in ("cmpc", "dnc-basic3d-dnn"):
        table[label] = {
            "mean_abs_delta_d": plug_in,
            "mean_abs_delta_vc": 0.01,
            "runs": 20,
            **entry,
            **_corrected("mean_abs_delta_vc", per_run * 0.01),
            "final_diameter_point": 14.0,
            "final_diameter_quad": 14.1,
            "ic_count_point": 0,
            "ic_count_quad": 0,
        }
    fig5 = tmp_path / "fig5"
    fig5.mkdir()
    (fig5 / "fig5.json").write_text(json.dumps({"table": table}))
    page = write_report(tmp_path, {"basic": ev.out, "fig5": fig5}, profile="test").read_text()
    assert f"<td>{plug_in:.4f}</td><td>{est:.4f}</td><td>[{lo:.4f}, {hi:.4f}]</td>" in page


@settings(max_examples=60, deadline=None)
@given(
    runs=st.integers(2, 12),
    steps=st.integers(1, 8),
    shift=st.floats(-3.0, 3.0),
    scale=st.floats(1e-3, 10.0),
    seed=st.integers(0, 2**16),
)
def test_fig5_interval_contains_its_estimate(runs, steps, shift, scale, seed):
    """Property: for any per-run differences the interval holds the estimate, both >= 0."""
    from neuroflock.workflows.compare_plants import mean_abs_estimate

    x = np.random.default_rng(seed).normal(shift, scale, size=(runs, steps))
    est, lo, hi = mean_abs_estimate(x, samples=200)
    assert 0.0 <= lo <= est <= hi


def _chromium() -> str | None:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None and os.environ.get("CI", "").lower() == "true":
        pytest.fail("chromium is required under CI (apt-get install chromium)")
    return found


CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1000,1400",
]

# Run in the page once it has loaded (images decoded, layout done): what a reader sees.
PROBE = """<script>window.addEventListener('load', () => {
  const vis = el => { if (!el) return false; const r = el.getBoundingClientRect();
    const s = getComputedStyle(el);
    return r.width > 0 && r.height > 0 && s.visibility !== 'hidden' && s.display !== 'none'; };
  const isH = el => /^H[1-6]$/.test(el.tagName);
  const header = document.querySelector('header#report-header');
  const claim = [...document.querySelectorAll('li.claim')].find(
    li => /95% interval: .*\\[.+\\]/.test(li.innerText) && /n = \\d+/.test(li.innerText));
  const fig3 = [...document.images].find(i => i.alt.startsWith('Fig. 3'));
  const out = {
    header: vis(header) && header.getBoundingClientRect().top < innerHeight,
    headerText: header ? header.innerText : '',
    claim: vis(claim), claimText: claim ? claim.innerText : '',
    fig3: vis(fig3) && fig3.complete && fig3.naturalWidth > 0,
    emptySections: [...document.querySelectorAll('section, header')]
      .filter(s => ![...s.children].some(c => !isH(c) && vis(c))).map(s => s.id),
    emptyHeadings: [...document.querySelectorAll('h1, h2, h3')].filter(h => {
      const n = h.nextElementSibling;
      return !n || !vis(n) || (isH(n) && +n.tagName[1] <= +h.tagName[1]); })
      .map(h => h.textContent),
    sections: document.querySelectorAll('section').length,
  };
  const pre = document.createElement('pre'); pre.id = 'probe';
  pre.textContent = JSON.stringify(out); document.body.appendChild(pre);
});</script>"""


def _probe(exe: str, page: Path, tmp_path: Path) -> dict:
    """Load ``page`` (with :data:`PROBE` added to a copy) in Chromium; the probe's answers."""
    probed = tmp_path / "probed.html"
    probed.write_text(page.read_text().replace("</body>", PROBE + "</body>"))
    dom = subprocess.run(
        [
            exe,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={tmp_path / 'profile-probe'}",
            "--virtual-time-budget=10000",
            "--dump-dom",
            probed.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    ).stdout
    found = re.search(r'<pre id="probe">(.*?)</pre>', dom, re.S)
    assert found, "the probe did not run in Chromium"
    return json.loads(htmllib.unescape(found.group(1)))


def test_chromium_renders_report(report, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("chromium not installed")
    # The synthetic page, with a real Fig. 3 from an evaluation in place of the stub.
    evals = _synthetic(tmp_path / "synthetic")
    shutil.copy(report[1].out / "fig3_curves.png", evals["basic"] / "fig3_curves.png")
    index = write_report(tmp_path / "synthetic", evals, profile="quick")
    seen = _probe(exe, index, tmp_path)
    assert seen["header"] and "quick profile" in seen["headerText"]
    assert "trained in this run" in seen["headerText"]
    assert seen["claim"] and "n = " in seen["claimText"]
    assert seen["fig3"]
    assert seen["sections"] >= 4 and seen["emptySections"] == []
    assert seen["emptyHeadings"] == []

    # And the first screen of the real evaluation's page is not blank.
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            exe,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={shot}",
            report[0].as_uri(),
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
    from neuroflock.workflows.report.tables import seed_groups, seed_table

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
        # Ensembles end like seeds (these two like seeds 1 and 2 of one model) but are none.
        "dnc-basic-dnn-s0+basic-dnn-s1+basic-dnn-s2": row(21.0, 0.01),
        "dnc-basic-lstm-s0+basic-lstm-s1": row(30.0, 0.01),
        "dnc-basic-lstm-s0+basic-lstm-s2": row(31.0, 0.01),
    }
    groups = seed_groups(rows)
    assert list(groups) == ["dnc-basic-dnn"] and len(groups["dnc-basic-dnn"]) == 3
    html_ = seed_table("Table I", {"rows": rows})
    assert "dnc-basic-dnn" in html_ and "24.0000" in html_ and "1.0000" in html_  # mean, SD
    assert "lstm" not in html_ and seed_table("T", {"rows": {"cmpc": rows["cmpc"]}}) == ""


# --- the trajectory player -------------------------------------------------------------


def _player_runs(data: dict, key: str, label: str) -> list[dict]:
    ev = next(e for e in data["evaluations"] if e["key"] == key)
    return next(c for c in ev["controllers"] if c["label"] == label)["runs"]


def test_player_data_decode_to_the_trajectory_within_the_step(report):
    """What the page stores gives back the control-step states within half a
    quantisation step, and the D and VC curves of the stored float states."""
    from neuroflock.spatial.metrics import diameter, velocity_convergence
    from neuroflock.workflows.player import QUANTUM, decode_series, player_data

    _, ev = report
    traj, _ = load_trajectory(ev.out / "reynolds" / "trajectories.npz")
    data = player_data({"basic": ev.out}, {"basic": ["reynolds", "absent"]})
    runs = _player_runs(data, "basic", "reynolds")
    assert [r["run"] for r in runs] == [0, 1] and data["skipped"] == []
    ctrl = slice(None, None, traj.eta)
    for r in runs:
        assert r["frames"] == traj.control_steps + 1
        assert r["steps"] == {"stride": traj.eta, "last": traj.control_steps * traj.eta}
        pos = decode_series(r["pos"], r["frames"], r["n"] + r["P"])
        want = traj.pos[r["run"], ctrl]
        assert r["pos"]["step"] == QUANTUM
        err = np.abs(pos[:, : r["n"]] - want).max()
        assert err <= QUANTUM / 2 + 1e-5
        assert err > 0  # quantised, not the float states themselves
        d = decode_series(r["D"], r["frames"], 1)[:, 0, 0]
        vc = decode_series(r["VC"], r["frames"], 1)[:, 0, 0]
        assert np.abs(d - diameter(want)).max() <= r["D"]["step"] / 2 + 1e-9
        vc_want = velocity_convergence(traj.vel[r["run"], ctrl])
        assert np.abs(vc - vc_want).max() <= r["VC"]["step"] / 2 + 1e-12


def _flight(folder: Path, label: str, runs: int, steps: int, wobble: float, close_at: int):
    """A hand-made obstacles-scenario file: 6 agents in a row moving along x (one pair
    closer than dmin = 2 at control step ``close_at`` only), a circle, a rotated
    rectangle, a target and a predator circling the flock."""
    from neuroflock.core.io import save_trajectory
    from neuroflock.core.trajectory import Trajectory

    eta, dt, n = 2, 0.1, 6
    s = np.arange(steps * eta + 1)[None, :, None]  # time-step index
    run = np.arange(runs)[:, None, None]
    a = np.arange(n)[None, None, :]
    x = 3.0 * a + 0.05 * s + run
    y = wobble * np.sin(0.2 * s + a)
    pos = np.stack(np.broadcast_arrays(x, y), -1)
    # At close_at, agents 0 and 1 are 1.9 apart (closer than dmin), 4 and 5 2.1 (not).
    pos[:, close_at * eta, 1, :] = pos[:, close_at * eta, 0, :] + [1.9, 0.0]
    pos[:, close_at * eta, 5, :] = pos[:, close_at * eta, 4, :] + [2.1, 0.0]
    vel = np.gradient(pos, dt, axis=1)
    ang = 0.1 * s[..., 0]
    pred = np.stack([8 + 12 * np.cos(ang), 12 * np.sin(ang)], -1)[:, :, None]
    pred = np.broadcast_to(pred, (runs, *pred.shape[1:])).copy()
    obstacles = np.tile(
        np.array([[0, 5.0, 8.0, 2.0, 0, 0], [1, 10.0, -8.0, 3.0, 1.0, 0.5]]), (runs, 1, 1)
    )
    traj = Trajectory(
        pos=pos.astype(np.float32),
        vel=vel.astype(np.float32),
        acc=np.zeros((runs, steps, n, 2), np.float32),
        pred_pos=pred.astype(np.float32),
        pred_vel=np.gradient(pred, dt, axis=1).astype(np.float32),
        obstacles=obstacles,
        target=np.tile([30.0, 5.0], (runs, 1)),
        dt=dt,
        eta=eta,
    )
    scen = {"name": "obstacles", "dmin": 2.0, "dpred_min": 4.0, "target_radius": 5.0}
    save_trajectory(folder / label / "trajectories.npz", traj, {"scenario": scen})
    return traj


PLAYER_PROBE_HEAD = """<script>window.__errors = [];
addEventListener('error', e => __errors.push(String(e.message)));
addEventListener('unhandledrejection', e => __errors.push(String(e.reason)));
const __err = console.error;
console.error = (...a) => { __errors.push(a.join(' ')); __err(...a); };</script>"""

# Drives the player as a reader would: pick an evaluation, a controller and a run, step,
# scrub, pick another controller (the run stays), play and pause; then reports the
# player's state after each and the inflate test vectors (VECTORS) decoded by the page's
# own inflate.
PLAYER_PROBE = """<script>addEventListener('load', () => {
  const root = document.getElementById('trajectory-player'), $ = id => document.getElementById(id);
  const state = () => Object.assign({}, root.dataset);
  const pick = (id, text) => { const s = $(id);
    s.value = [...s.options].find(o => o.textContent === text).value;
    s.dispatchEvent(new Event('change')); };
  const out = {first: state()};
  pick('pl-eval', 'obstacles'); pick('pl-ctrl', 'dmpc'); pick('pl-run', 'run 1');
  out.selected = state();
  for (let i = 0; i < 3; i++) $('pl-step').click();
  out.stepped = state();
  $('pl-back').click();
  out.back = state();
  const s = $('pl-scrub'); s.value = CLOSE; s.dispatchEvent(new Event('input'));
  out.close = state();
  pick('pl-ctrl', 'cmpc');
  out.cmpc = state(); out.cmpcScene = $('pl-scene').toDataURL();
  $('pl-play').click();
  setTimeout(() => { $('pl-play').click(); out.played = state(); }, 1500);
  setTimeout(() => {
    out.paused = state();
    out.inflated = VECTORS.map(([b64, size]) => Array.from(root.player.inflate(
      Uint8Array.from(atob(b64), c => c.charCodeAt(0)), size)).join(','));
    out.errors = window.__errors;
    const pre = document.createElement('pre'); pre.id = 'probe';
    pre.textContent = JSON.stringify(out); document.body.appendChild(pre);
  }, 2500);
});</script>"""


def _run_probe(
    exe: str, page: str, tmp_path: Path, name: str, fragment: str = ""
) -> tuple[dict | None, list[str]]:
    """Open ``page`` (HTML text) at ``fragment`` in Chromium; the probe's JSON and the
    console lines that report an uncaught error."""
    path = tmp_path / f"{name}.html"
    path.write_text(page)
    done = subprocess.run(
        [
            exe,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={tmp_path / ('profile-' + name)}",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=10000",
            "--dump-dom",
            path.as_uri() + fragment,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    console = [line for line in done.stderr.splitlines() if ":CONSOLE" in line]
    uncaught = [line for line in console if "Uncaught" in line or "Error" in line]
    found = re.search(r'<pre id="probe">(.*?)</pre>', done.stdout, re.S)
    return (json.loads(htmllib.unescape(found.group(1))) if found else None), uncaught


def _assert_drawn_to_scale(seen: dict, path: Path) -> None:
    """The cmpc scene of run 1 at frame 0: one scale for the whole run (its largest
    reach from the centroid, as the player frames it), and each agent a disk of
    diameter dmin = 2 at its position about the centroid."""
    import base64
    import io

    from PIL import Image

    state = seen["cmpc"]
    assert (state["controller"], state["run"], state["frame"]) == ("cmpc", "1", "0")
    traj, _ = load_trajectory(path)
    pos = traj.pos[1, :: traj.eta].astype(float)
    centre = pos.mean(axis=1, keepdims=True)
    half = max(5.0, float(np.abs(pos - centre).max()))
    png = base64.b64decode(seen["cmpcScene"].split(",", 1)[1])
    with Image.open(io.BytesIO(png)) as im:
        px = np.asarray(im.convert("RGB"), dtype=int)
    width = px.shape[1]
    scale = width / (2 * (1.25 * half + 2.0))
    assert float(state["scale"]) == pytest.approx(scale, rel=1e-3)
    for x, y in pos[0, :4] - centre[0, 0]:
        col, row = width / 2 + x * scale, width / 2 - y * scale
        for dx, dy, inside in ((0, 0, True), (0.8, 0, True), (0, 1.2, False), (0, -1.2, False)):
            r, g, b = px[round(row - dy * scale), round(col + dx * scale)]
            if inside:  # the agent's blue disk
                assert b > r + 60, (x, y, dx, dy)
            else:  # white beyond its radius of dmin / 2
                assert min(r, g, b) > 235, (x, y, dx, dy)


def test_chromium_player_selects_a_run_steps_and_logs_no_error(report, tmp_path):
    import base64
    import zlib

    exe = _chromium()
    if exe is None:
        pytest.skip("chromium not installed")
    _, ev = report
    close_at, steps = 20, 40
    rows = {
        label: _row(label, "obstacles", 30.0, 1.0, 0.1, 0.01, runs=2, steps=steps)
        for label in ("cmpc", "dmpc")
    }
    folder = _evaluation(tmp_path / "obstacles", rows, {}, {}, {})
    _flight(folder, "cmpc", 2, steps, 0.5, close_at)
    traj = _flight(folder, "dmpc", 2, steps, 1.5, close_at)
    index = write_report(tmp_path / "site", {"basic": ev.out, "obstacles": folder}, profile="test")
    page = index.read_text()
    assert page.count("id='player-data'") == 1
    # Nothing from the network: no script, style or image but inline ones.
    assert not re.search(r"""<script[^>]*\ssrc=|(src|href)=["']?(https?:)?//""", page)

    # The page's inflate against zlib's three kinds of block: stored, fixed, dynamic.
    raw = bytes(np.random.default_rng(3).integers(0, 8, 600, dtype=np.uint8))
    streams = [zlib.compress(raw, 0)]
    fixed = zlib.compressobj(9, zlib.DEFLATED, 15, 9, zlib.Z_FIXED)
    streams.append(fixed.compress(raw) + fixed.flush())
    streams.append(zlib.compress(raw, 9))
    vectors = json.dumps([[base64.b64encode(s).decode(), len(raw)] for s in streams])
    probe = PLAYER_PROBE.replace("CLOSE", str(close_at)).replace("VECTORS", vectors)
    probed = page.replace("<head>", "<head>" + PLAYER_PROBE_HEAD, 1).replace(
        "</body>", probe + "</body>"
    )
    seen, uncaught = _run_probe(exe, probed, tmp_path, "player")
    assert seen is not None, "the probe did not run in Chromium"
    assert seen["errors"] == [] and uncaught == []
    assert seen["first"]["ready"] == "1" and seen["first"]["eval"] == "basic"
    sel, stepped = seen["selected"], seen["stepped"]
    assert (sel["eval"], sel["controller"], sel["run"], sel["frame"]) == (
        "obstacles",
        "dmpc",
        "1",
        "0",
    )
    assert int(sel["frames"]) == steps + 1
    # Stepping moves the frame and redraws both the flock and the curves' cursor.
    assert stepped["frame"] == "3" and seen["back"]["frame"] == "2"
    assert stepped["sceneHash"] != sel["sceneHash"]
    assert stepped["curvesHash"] != sel["curvesHash"]
    assert float(stepped["time"]) == pytest.approx(3 * traj.eta * traj.dt)
    # The close pair is marked at the frame where it is, and only there.
    pos = traj.pos[1, :: traj.eta]
    i, j = np.triu_indices(pos.shape[1], 1)
    close = (np.linalg.norm(pos[:, i] - pos[:, j], axis=-1) < 2.0).sum(axis=1)
    assert close[close_at] == 1 and close[3] == 0
    assert seen["close"]["frame"] == str(close_at) and seen["close"]["closePairs"] == "1"
    assert stepped["closePairs"] == "0"
    # Play advanced from frame 0 (a new controller starts there), pause stopped it.
    assert int(seen["played"]["frame"]) > 0 and seen["paused"] == seen["played"]
    _assert_drawn_to_scale(seen, tmp_path / "obstacles" / "cmpc" / "trajectories.npz")
    assert seen["inflated"] == [",".join(map(str, raw))] * 3

    # A fragment opens a run at a frame (what scripts/player_screenshot.py uses).
    seen, uncaught = _run_probe(exe, probed, tmp_path, "fragment", "#player=obstacles/dmpc/1/7")
    assert seen is not None and uncaught == [] and seen["errors"] == []
    opened = [seen["first"][k] for k in ("eval", "controller", "run", "frame")]
    assert opened == ["obstacles", "dmpc", "1", "7"]

    # The checks above would see an error: a page that throws is caught.
    broken = "<html><head></head><body><script>null.x</script></body></html>"
    broken = broken.replace("<head>", "<head>" + PLAYER_PROBE_HEAD)
    _, uncaught = _run_probe(exe, broken, tmp_path, "broken")
    assert uncaught


def _quick_sized(folder: Path, labels: list[str], steps: int = 334) -> None:
    """Trajectory files of the quick profile's size (30 agents, 334 control steps, the
    3 runs the player keeps) whose accelerations are white noise: harder to compress
    than the flocks of a quick run (14 kB a run against at most 12.7 kB measured)."""
    from neuroflock.core.io import save_trajectory
    from neuroflock.core.trajectory import Trajectory

    rng = np.random.default_rng(0)
    runs, n, dt = 3, 30, 0.3
    acc = rng.normal(0.0, 0.5, (runs, steps + 1, n, 2))
    vel = np.cumsum(acc * dt, axis=1) * 0.5 + [1.0, 0.0]
    pos = np.cumsum(vel * dt, axis=1) + rng.uniform(-15, 15, (runs, 1, n, 2))
    none = np.zeros((runs, steps + 1, 0, 2), np.float32)
    for label in labels:
        traj = Trajectory(
            pos=pos.astype(np.float32),
            vel=vel.astype(np.float32),
            acc=acc[:, :steps].astype(np.float32),
            pred_pos=none,
            pred_vel=none,
            obstacles=np.zeros((runs, 0, 6)),
            target=np.zeros((runs, 2)),
            dt=dt,
            eta=1,
        )
        save_trajectory(folder / label / "trajectories.npz", traj, {"scenario": {}})


def _data_size(data: dict) -> int:
    """The player data's size as its budget counts it (compact JSON)."""
    return len(json.dumps(data["evaluations"], separators=(",", ":")))


def test_player_data_stays_within_its_budget(tmp_path):
    """At the quick profile's sizes 20 controllers fit the budget with 3 runs each (the
    quick page plays about 40 with its filtered Table III rows: 2 runs each); a smaller
    budget keeps fewer runs, then fewer frames, and the data still decode."""
    from neuroflock.workflows.player import PLAYER_BYTES, decode_series, player_data

    labels = ["cmpc", "dmpc", "reynolds", "dnc-a", "dnc-b"]
    _quick_sized(tmp_path, labels)
    full = player_data({"basic": tmp_path}, {"basic": labels})
    assert full["runs"] == 3 and full["max_frames"] == 400
    assert 4 * _data_size(full) <= PLAYER_BYTES
    fewer = player_data({"basic": tmp_path}, {"basic": labels}, budget=_data_size(full) // 2)
    assert fewer["runs"] == 1 and fewer["max_frames"] == 400
    assert _data_size(fewer) <= _data_size(full) // 2
    budget = _data_size(full) // 8
    thin = player_data({"basic": tmp_path}, {"basic": labels}, budget=budget)
    assert thin["runs"] == 1 and thin["max_frames"] < 400 and _data_size(thin) <= budget
    (run,) = _player_runs(thin, "basic", "cmpc")
    traj, _ = load_trajectory(tmp_path / "cmpc" / "trajectories.npz")
    stride = run["steps"]["stride"]
    assert stride > 1 and run["steps"]["last"] == 334
    want = traj.pos[0, [*range(0, 334, stride), 334]]
    got = decode_series(run["pos"], run["frames"], run["n"])
    assert np.abs(got - want).max() <= run["pos"]["step"] / 2 + 1e-4


def test_player_names_what_it_leaves_out(report, tmp_path, monkeypatch):
    """A file that does not read and a flock too large to draw are named, not dropped in
    silence; with no trajectory file at all the page has no player section."""
    from neuroflock.workflows import player

    _, ev = report
    broken = tmp_path / "broken"
    (broken / "cmpc").mkdir(parents=True)
    (broken / "cmpc" / "trajectories.npz").write_bytes(b"not a zip")
    data = player.player_data(
        {"basic": ev.out, "x": broken}, {"basic": ["reynolds"], "x": ["cmpc"]}
    )
    assert [e["key"] for e in data["evaluations"]] == ["basic"]
    (why,) = data["skipped"]
    assert "trajectories.npz" in why and why in player.player_html(data)
    monkeypatch.setattr(player, "MAX_AGENTS", 4)
    data = player.player_data({"basic": ev.out}, {"basic": ["reynolds"]})
    assert data["evaluations"] == [] and data["skipped"] == [
        "reynolds: 8 agents, more than the player draws (4)"
    ]
    assert "player-data" not in player.player_html(data)
    page = write_report(tmp_path / "site", {"basic": ev.out}, profile="test").read_text()
    assert "Trajectory player" in page and "8 agents, more than the player draws" in page
    assert player.player_html(player.player_data({}, {})) == ""
    plain = tmp_path / "plain"
    page = write_report(plain, _synthetic(plain), profile="quick").read_text()
    assert "Trajectory player" not in page and "player-data" not in page


def test_robustness_section_shows_each_sweep(tmp_path):
    folder = tmp_path / "robustness"
    folder.mkdir()
    rows = [
        {
            "level": 0.0,
            "controller": "cmpc",
            "runs": 10,
            "final_diameter_mean": 21.9,
            "ic_rate": 0.0,
        },
        {
            "level": 0.5,
            "controller": "cmpc",
            "runs": 10,
            "final_diameter_mean": 27.25,
            "ic_rate": 0.012,
        },
    ]
    (folder / "robustness_noise.json").write_text(json.dumps({"kind": "noise", "rows": rows}))
    (folder / "robustness_delay.json").write_text("{not json")
    page = write_report(
        tmp_path, _synthetic(tmp_path), profile="quick", extras=ReportExtras(robustness=folder)
    ).read_text()
    assert "Robustness to noise" in page
    assert "<td>0.5</td><td>cmpc</td><td>27.2500</td><td>1.20%</td>" in page
    assert "robustness_delay.json: unreadable, not shown." in page
    assert "OC rate" not in page.split("Robustness to noise")[1].split("</table>")[0]


def test_set_models_and_filtered_rows_keep_their_own_labels():
    """A set model (#27) or a message model (#41) is not the paper's DNC-DNN: its rows
    carry no paper figure."""
    assert paper_name("dnc-basic-dnn") == "DNC-DNN"
    assert paper_name("dnc-basic-lstm-s1") == "DNC-LSTM"
    labels = ("dnc-basic-set", "dnc-basic-set-s2", "dnc-basic-dnn@cbf", "dnc-predator-message")
    for label in labels:
        assert paper_name(label) == label
    # "-set" or "-message" inside a longer word is no set or message model.
    assert paper_name("dnc-my-settled-dnn") == "DNC-DNN"
    assert paper_name("dnc-my-messages-dnn") == "DNC-DNN"


def test_each_claim_is_judged_for_the_paper_style_and_the_recommended_model(tmp_path):
    """A small folder: basic (CMPC, the paper's DNN, the recommended set model) and
    obstacles (DMPC, the paper's DNN, the recommended three-seed ensemble): the claims
    table gives both verdicts of each claim side by side, and each column's count."""
    from neuroflock.workflows.report.claims import claim_pairs, recommended_label

    ens = recommended_label("obstacles")
    assert ens == "dnc-obstacles-set-seed0+obstacles-set-seed1+obstacles-set-seed2"
    basic = {
        "cmpc": _row("cmpc", "basic", 22.0, 1.0, 0.03, 0.01),
        "dnc-basic-dnn": _row("dnc-basic-dnn", "basic", 25.0, 2.0, 0.02, 0.01),
        "dnc-basic-set": _row("dnc-basic-set", "basic", 22.3, 1.0, 0.02, 0.01),
    }
    obstacles = {
        "dmpc": _row("dmpc", "obstacles", 40.0, 5.0, 0.2, 0.1, oc=40),
        "dnc-obstacles-dnn": _row("dnc-obstacles-dnn", "obstacles", 30.0, 4.0, 0.1, 0.05, oc=60),
        ens: _row(ens, "obstacles", 31.0, 4.0, 0.1, 0.05, oc=5),
    }
    folders = {
        "basic": _evaluation(tmp_path / "eval" / "basic", basic, {}, {}, {}),
        "obstacles": _evaluation(tmp_path / "eval" / "obstacles", obstacles, {}, {}, {}),
    }
    pairs = claim_pairs({k: load_evaluation(f) for k, f in folders.items()})
    got = {
        p.topic: ([(c.text.split()[2], c.passed) for c in p.paper], p.recommended.passed)
        for p in pairs
    }
    assert got == {
        "Table I: final diameter within 10% of CMPC's": ([("dnc-basic-dnn", False)], True),
        "Table III: OC rate below our DMPC's": ([("dnc-obstacles-dnn", False)], True),
    }
    page = write_report(tmp_path / "report", folders, profile="quick").read_text()
    table = page[page.index("<table class='claims-pairs'>") :]
    table = table[: table.index("</table>")]
    assert "paper-style models (the reproduction): 0 of 2 PASS" in table
    assert "recommended model (what a user gets): 2 of 2 PASS" in table
    assert table.count("<tr>") == 3 and ens in table
