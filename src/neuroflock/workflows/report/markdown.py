"""The documentation's results pages, generated from result folders (never hand-edited).

:func:`write_results_pages` turns a ``neuroflock reproduce`` folder, robustness sweep
folders (``neuroflock evaluate --sweep``, ``scripts/robustness.sh``) and safety sweep
folders (``studies/safety_table.py run``) into Markdown pages with their figures:

- ``index.md``: the paper's claims (PASS/FAIL with their intervals, as the report judges
  them), one table per evaluation beside the paper's numbers, the flock-size sweep,
  Fig. 3 and Fig. 5;
- ``robustness.md``: one table and one figure per sweep kind and folder;
- ``safety.md``: every controller with and without the safety filter.

Each table is stamped with the profile, the git commit and the machine its folder
came from (``stamp.json`` of a reproduce folder, the ``stamp`` of a sweep's JSON;
"not recorded" for a folder written before they were). What each figure means is said
once, at the top of its page. The report's own judgement is reused
(:func:`~.claims.claims`), so a page and ``index.html`` never disagree.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from neuroflock.core.io import write_text
from neuroflock.core.version import STAMP_FILE
from neuroflock.workflows import paper
from neuroflock.workflows.report.claims import claims, load_evaluation, our_dmpc, paper_name
from neuroflock.workflows.report.intervals import finite
from neuroflock.workflows.report.provenance import read_json, read_toml

EVAL_ORDER = (
    "basic",
    "collision",
    "collision_n35",
    "obstacles",
    "obstacles_m10",
    "predator",
    "basic3d",
)
"""Evaluation folders of a reproduce run, in the paper's order (others follow)."""

INDEX_INTRO = """\
A `neuroflock reproduce` run flies every controller (CMPC, DMPC, Reynolds and the
learned DNCs) on the same initial states of the evaluation seed, which no model saw in
training, for 100 time units per run. **Diameter** is the flock's largest pairwise
distance at the end (smaller is tighter), **VC** the velocity convergence at the end
(the mean squared deviation of the velocities from their mean: smaller is more
aligned), **IC/OC/PC** the share of agent states within `dmin` of another agent, within
`dmin` of an obstacle, or within `dpred_min` of the predator, and **components** the
number of connected groups at the end (1: one flock). Intervals are 95%: Student t over
the runs for means, Wilson over states for rates. A claim PASSes when our point
estimates meet the paper's statement; "unsettled" when its interval reaches across the
threshold (more runs could flip it). Fig. 3 plots the diameter and VC over time, mean
over the runs; Fig. 5 the difference between 3D point masses and quadrotors flown by
the same controller."""

ROBUSTNESS_INTRO = """\
Each table holds one perturbation at increasing levels, the others off, on the same
initial states (seed 0); the metrics read the true state, never what the controller
sensed. **noise**: the SD of each sensed neighbour's position (length) and velocity
(length / time); **delay**: observations this many control steps old; **dropout**: the
probability that a sensed neighbour is lost for a control step; **wind**: a uniform wind
acceleration as a fraction of `amax`; **actuation**: noise on the applied acceleration as
a fraction of `amax`. A controller is robust where its row stays near its level-0 row:
the diameter and VC small, no collisions, one component. The model of each perturbation
is on the [robustness page](../robustness.md)."""

SAFETY_INTRO = """\
Each controller flies the same initial states (seed 0) without the filter and behind it
(`--safety cbf`). **IC/OC/PC** count colliding agent states; **min dist** is the smallest
distance between two agents over every run (the filter guarantees at least `dmin` = 2
for the point mass), **min obst** the smallest agent-obstacle distance; **D change** is
the filter's cost in final diameter; **modified** the share of agent-steps whose
acceleration the filter changed, **mean dA** by how much; **infeasible** counts steps
where no acceleration met every constraint (the guarantee holds where it is 0), and
**uncert** agent-steps with more agents in range than neighbour slots. The proof is on
the [safety filter's page](../safety.md)."""


def stamp_line(stamp: Mapping[str, Any] | None) -> str:
    """``profile P, commit C, machine M`` of a stamp (``not recorded`` where missing)."""
    s = dict(stamp or {})
    commit = s.get("git_commit") or "not recorded"
    parts = [
        f"profile `{s['profile']}`" if s.get("profile") else "",
        f"commit `{str(commit)[:12]}`",
        f"machine: {s.get('machine') or 'not recorded'}",
        f"neuroflock {s['version']}" if s.get("version") else "",
    ]
    return "*From " + ", ".join(p for p in parts if p) + ".*"


def _fmt(x: Any, digits: int = 3) -> str:
    if isinstance(x, bool) or x is None:
        return "-"
    if isinstance(x, int):
        return f"{x:,}"
    return f"{x:.{digits}f}" if finite(x) else "-"


def _rate(x: Any) -> str:
    return f"{100 * x:.2f}%" if finite(x) else "-"


def _table(head: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return [*out, ""]


def _copy(src: Path, img_dir: Path, name: str) -> str | None:
    """Copy figure ``src`` into ``img_dir`` as ``name``; its page-relative path."""
    if not src.is_file():
        return None
    img_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, img_dir / name)
    return f"{img_dir.name}/{name}"


# --- the reproduce folder --------------------------------------------------------------------


def evaluation_table(key: str, ev: Mapping[str, Any]) -> list[str]:
    """One evaluation's rows beside the paper's diameter and VC (Tables I-III)."""
    ref = paper.FLOCKING.get(key.split("_")[0], {})
    rows = []
    for label, r in ev["rows"].items():
        p = ref.get(paper_name(label))
        rows.append(
            [
                f"`{label}`",
                _fmt(r.get("runs")),
                f"{_fmt(r.get('final_diameter_mean'), 2)} ± {_fmt(r.get('final_diameter_sd'), 2)}",
                f"{_fmt(r.get('final_vc_mean'), 4)} ± {_fmt(r.get('final_vc_sd'), 4)}",
                _rate(r.get("ic_rate")),
                _rate(r.get("oc_rate")),
                _rate(r.get("pc_rate")),
                _fmt(r.get("components_final_mean"), 2),
                f"{p[0]:.2f}" if p else "-",
                f"{p[2]:.4f}" if p else "-",
            ]
        )
    head = ["controller", "runs", "diameter ± SD", "VC ± SD", "IC", "OC", "PC"]
    return _table([*head, "components", "paper diameter", "paper VC"], rows)


def _dmpc_cfgs(folders: Mapping[str, Path], loaded: Mapping[str, Any]) -> dict[str, str]:
    out = {}
    for key, ev in loaded.items():
        for label in ev["rows"]:
            if paper_name(label) == "DMPC":
                out[key] = our_dmpc(
                    read_toml(folders[key] / label / "config.toml").get("dmpc") or {}
                )
    return out


def reproduce_page(root: Path, img_dir: Path) -> str:
    """The Markdown of a reproduce folder: claims, tables, sweeps' sizes, figures."""
    eval_root = root / "eval"
    found = {p.name: p for p in sorted(eval_root.glob("*")) if (p / "evaluation.json").is_file()}
    found.pop("chain", None)  # the chain check is no claim (the report shows it apart)
    keys = [k for k in EVAL_ORDER if k in found] + [k for k in found if k not in EVAL_ORDER]
    folders = {k: found[k] for k in keys}
    loaded = {k: load_evaluation(p) for k, p in folders.items()}
    stamp = read_json(root / STAMP_FILE)
    out = ["# Results: the paper's tables", "", INDEX_INTRO, "", stamp_line(stamp), ""]
    out += [f"Generated from `{root.name}` by `python scripts/results_pages.py`.", ""]
    cl = claims(loaded, _dmpc_cfgs(folders, loaded))
    if cl:
        out += ["## The paper's claims", ""]
        for c in cl:
            verdict = "PASS" if c.passed else "FAIL"
            unsettled = " (unsettled)" if c.settled is False else ""
            extra = f"; 95% CI {c.interval}" if c.interval else ""
            n = f"; n = {c.n:,} {c.unit}".rstrip() if c.n is not None else ""
            out.append(f"- **{verdict}**{unsettled} {c.text}: {c.detail}{extra}{n}")
        out.append("")
    for key in keys:
        out += [f"## {key}", "", *evaluation_table(key, loaded[key])]
        fig = _copy(folders[key] / "fig3_curves.png", img_dir, f"{key}_fig3.png")
        if fig:
            out += [f"![Fig. 3 {key}: diameter and VC over time]({fig})", ""]
    out += _sizes_section(eval_root / "sizes", img_dir)
    out += _fig5_section(eval_root / "fig5", img_dir)
    return "\n".join(out)


def _sizes_section(folder: Path, img_dir: Path) -> list[str]:
    doc = read_json(folder / "sizes.json")
    if not doc or not isinstance(doc.get("rows"), list):
        return []
    rows = [
        [
            _fmt(r.get("agents")),
            f"`{r.get('controller')}`",
            _fmt(r.get("final_diameter_mean"), 2),
            _fmt(r.get("final_vc_mean"), 4),
            _rate(r.get("ic_rate")),
            _fmt(r.get("step_ms"), 2),
        ]
        for r in doc["rows"]
    ]
    out = ["## Flock size", "", "Metrics and milliseconds per control step against flock size.", ""]
    out += _table(["agents", "controller", "diameter", "VC", "IC", "ms/step"], rows)
    fig = _copy(folder / "sizes_ms.png", img_dir, "sizes_ms.png")
    return out + ([f"![ms per control step against flock size]({fig})", ""] if fig else [])


def _fig5_section(folder: Path, img_dir: Path) -> list[str]:
    doc = read_json(folder / "fig5.json")
    table = (doc or {}).get("table") or {}
    if not table:
        return []
    rows = [
        [
            f"`{k}`",
            _fmt(v.get("runs")),
            _fmt(v.get("mean_abs_delta_d"), 4),
            _fmt(v.get("mean_abs_delta_vc"), 5),
            _fmt(v.get("final_diameter_point"), 3),
            _fmt(v.get("final_diameter_quad"), 3),
        ]
        for k, v in table.items()
    ]
    out = ["## Fig. 5: point masses against quadrotors", ""]
    head = ["controller", "runs", "mean abs dD", "mean abs dVC", "D point", "D quad"]
    out += _table(head, rows)
    fig = _copy(folder / "fig5.png", img_dir, "fig5.png")
    return out + ([f"![Fig. 5]({fig})", ""] if fig else [])


# --- robustness and safety sweeps ---------------------------------------------------------

ROBUST_COLUMNS = (
    ("final_diameter_mean", "diameter", _fmt),
    ("final_vc_mean", "VC", lambda x: _fmt(x, 4)),
    ("ic_rate", "IC", _rate),
    ("oc_rate", "OC", _rate),
    ("pc_rate", "PC", _rate),
    ("components_final_mean", "components", lambda x: _fmt(x, 2)),
    ("min_distance", "min dist", lambda x: _fmt(x, 2)),
)


def robustness_section(folder: Path, img_dir: Path) -> list[str]:
    """A folder's sweeps: per ``robustness_KIND.json`` a table and its figure."""
    out = [f"## {folder.name}", ""]
    for path in sorted(folder.glob("robustness_*.json")):
        doc = read_json(path) or {}
        rows = doc.get("rows")
        if not isinstance(rows, list) or not rows:
            continue
        kind = str(doc.get("kind", path.stem.removeprefix("robustness_")))
        scen = (doc.get("config") or {}).get("scenario", {})
        where = f"{scen.get('name', '?')}, {scen.get('agents', '?')} agents"
        out += [f"### {kind} ({where})", "", stamp_line(doc.get("stamp")), ""]
        cols = [c for c in ROBUST_COLUMNS if any(c[0] in r for r in rows)]
        body = [
            [f"{r.get('level', 0):g}", f"`{r.get('controller')}`", _fmt(r.get("runs"))]
            + [fmt(r.get(k)) for k, _, fmt in cols]
            for r in rows
        ]
        out += _table([kind, "controller", "runs", *(t for _, t, _ in cols)], body)
        fig = _copy(path.with_suffix(".png"), img_dir, f"{folder.name}_{kind}.png")
        if fig:
            out += [f"![metrics against {kind}]({fig})", ""]
    return out


def safety_rows(folder: Path) -> list[dict[str, Any]]:
    """Every row of the ``*.jsonl`` files of a safety sweep folder."""
    rows = []
    for path in sorted(folder.glob("*.jsonl")):
        rows += [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return rows


def safety_section(folder: Path) -> list[str]:
    """With and without the filter, per (agents, scenario, controller)."""
    groups: dict[tuple, dict[str, dict[str, Any]]] = {}
    for r in safety_rows(folder):
        key = (r.get("agents"), r.get("scenario"), r.get("obstacles"), r.get("controller"))
        groups.setdefault((*key, r.get("model") or ""), {})[str(r.get("filter"))] = r
    body = []
    for (n, scen, obstacles, ctrl, model), by in groups.items():
        base = by.get("none")
        for filt in ("none", "cbf"):
            r = by.get(filt)
            if r is None:
                continue
            d, d0 = r.get("final_diameter_mean"), (base or {}).get("final_diameter_mean")
            change = (
                f"{100 * (d / d0 - 1):+.1f}%" if filt == "cbf" and finite(d) and finite(d0) else ""
            )
            where = f"{scen} ({obstacles})" if scen == "obstacles" else str(scen)
            body.append(
                [_fmt(n), _fmt(r.get("runs")), where, f"`{model or ctrl}`", filt]
                + [_fmt(r.get(k)) for k in ("ic_count", "oc_count", "pc_count")]
                + [_fmt(r.get(k), 2) for k in ("min_distance", "min_obstacle_distance")]
                + [_fmt(d, 2), change, _rate(r.get("modified_fraction"))]
                + [_fmt(r.get("mean_delta_acc"), 4), _fmt(r.get("infeasible_steps"))]
                + [_fmt(r.get("uncertified_steps"))]
            )
    head = ["n", "runs", "scenario", "controller", "filter", "IC", "OC", "PC", "min dist"]
    head += ["min obst", "D", "D change", "modified", "mean dA", "infeasible", "uncert"]
    stamp = read_json(folder / STAMP_FILE)
    return [f"## {folder.name}", "", stamp_line(stamp), "", *_table(head, body)]


def write_results_pages(
    out: str | Path,
    report: str | Path | None = None,
    robustness: Sequence[str | Path] = (),
    safety: Sequence[str | Path] = (),
) -> list[Path]:
    """Write ``out/index.md`` (from ``report``, a reproduce folder), ``out/robustness.md``
    (from the sweep folders ``robustness``; a reproduce folder's ``eval/robustness``
    when none is given) and ``out/safety.md`` (from ``safety``), figures in
    ``out/img/``. A page whose folders are not given is left as it is. Returns the
    pages written."""
    out = Path(out)
    img = out / "img"
    written = []
    if report is not None:
        write_text(out / "index.md", reproduce_page(Path(report), img))
        written.append(out / "index.md")
        if not robustness and (Path(report) / "eval" / "robustness").is_dir():
            robustness = [Path(report) / "eval" / "robustness"]
    if robustness:
        lines = ["# Results: robustness", "", ROBUSTNESS_INTRO, ""]
        for folder in robustness:
            lines += robustness_section(Path(folder), img)
        write_text(out / "robustness.md", "\n".join(lines))
        written.append(out / "robustness.md")
    if safety:
        lines = ["# Results: the safety filter", "", SAFETY_INTRO, ""]
        for folder in safety:
            lines += safety_section(Path(folder))
        write_text(out / "safety.md", "\n".join(lines))
        written.append(out / "safety.md")
    return written
