"""The Tables section: our flocking and collision numbers beside the paper's, spread
over training seeds, time per control step and the flock-size sweep.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from neuroflock.controllers.dnc import ENSEMBLE_SEP
from neuroflock.workflows import paper
from neuroflock.workflows.report.cells import (
    bounds,
    components_cell,
    esc,
    html_block,
    num,
    pct,
    percent,
    row_name,
    with_bounds,
)
from neuroflock.workflows.report.claims import REFERENCES, paper_name
from neuroflock.workflows.report.intervals import (
    mean_interval,
    rate_interval,
    relative_difference,
    states,
)

# --- tables ------------------------------------------------------------------------------


def _paper_cell(p: tuple[float, ...] | None, i: int, sd: int | None = None) -> str:
    if not p:
        return "<td>-</td>"
    text = num(p[i]) + (f" &plusmn; {num(p[sd])}" if sd is not None else "")
    return f"<td>{text}</td>"


def flocking_table(key: str, ev: dict[str, Any], title: str) -> str:
    ref = paper.FLOCKING.get(key.split("_")[0], {})
    ref_name = REFERENCES.get(key)
    ref_label = next((k for k in ev["rows"] if paper_name(k) == ref_name), None)
    who = "our DMPC" if ref_name == "DMPC" else ref_name
    vs = f"<th>diameter vs {who} (95% CI)</th><th>VC vs {who} (95% CI)</th>" if ref_label else ""
    head = (
        "<tr><th>Model</th><th>runs</th><th>diameter</th><th>SD</th><th>95% CI diameter</th>"
        f"<th>VC</th><th>SD</th><th>95% CI VC</th>{vs}<th>IC</th><th>components</th>"
        "<th>ms/step</th><th>paper diameter</th><th>paper VC</th><th>diameter / paper</th></tr>"
    )
    body = []
    for label, r in ev["rows"].items():
        p = ref.get(paper_name(label))
        ratio = f"{r['final_diameter_mean'] / p[0]:.3f}" if p else "-"
        cells = ""
        if ref_label:
            if label == ref_label:
                cells = "<td>-</td><td>-</td>"
            else:
                d = relative_difference(ev, label, ref_label, "final_diameter")
                v = relative_difference(ev, label, ref_label, "final_vc")
                cells = f"<td>{with_bounds(d, pct)}</td><td>{with_bounds(v, pct)}</td>"
        body.append(
            f"<tr><td>{row_name(label, r)}</td><td>{num(r.get('runs'))}</td>"
            f"<td>{num(r['final_diameter_mean'])}</td>"
            f"<td>{num(r.get('final_diameter_sd'))}</td>"
            f"<td>{bounds(mean_interval(r, 'final_diameter'))}</td>"
            f"<td>{num(r['final_vc_mean'])}</td><td>{num(r.get('final_vc_sd'))}</td>"
            f"<td>{bounds(mean_interval(r, 'final_vc'))}</td>{cells}"
            f"<td>{num(r.get('ic_count'))}</td>{components_cell(r)}"
            f"<td>{num(r.get('step_ms'))}</td>{_paper_cell(p, 0, 1)}{_paper_cell(p, 2)}"
            f"<td>{ratio}</td></tr>"
        )
    return html_block(title, f"<table>{head}{''.join(body)}</table>")


SEED_SUFFIX = re.compile(r"^(?P<model>.+)-s(?P<seed>\d+)$")
"""A model trained with several seeds is labelled ``NAME-sK`` (reproduce's model_names)."""
SEED_METRICS = (
    ("final_diameter_mean", "diameter"),
    ("final_vc_mean", "VC"),
    ("ic_rate", "IC rate"),
    ("components_final_mean", "components"),
)


def seed_groups(rows: dict[str, dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Rows of one model over its training seeds, by the label without ``-sK``; only
    models with at least two seeds."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for label, row in rows.items():
        m = SEED_SUFFIX.match(label)
        # The seeds' ensemble (dnc-A-s0+A-s1+A-s2) ends like a seed but is none.
        if m and ENSEMBLE_SEP not in label:
            groups.setdefault(m.group("model"), []).append(row)
    return {k: v for k, v in groups.items() if len(v) > 1}


def seed_table(title: str, ev: dict[str, Any]) -> str:
    """Mean and SD over training seeds of each seeded DNC's row ('' if none)."""
    groups = seed_groups(ev["rows"])
    if not groups:
        return ""
    head = "<tr><th>Model</th><th>seeds</th>" + "".join(
        f"<th>{esc(name)}: mean</th><th>SD</th>" for _, name in SEED_METRICS
    )
    body = []
    for label, rows in groups.items():
        cells = []
        for key, _ in SEED_METRICS:
            v = np.array([float(r[key]) for r in rows])
            cells.append(f"<td>{num(v.mean(), rate=key == 'ic_rate')}</td>")
            cells.append(f"<td>{num(v.std(ddof=1), rate=key == 'ic_rate')}</td>")
        body.append(f"<tr><td>{esc(label)}</td><td>{len(rows)}</td>{''.join(cells)}</tr>")
    return f"<h3>{esc(title)}: across training seeds</h3><table>{head}</tr>{''.join(body)}</table>"


SAFETY = {
    "ic": ("IC (agent-agent)", "min_distance"),
    "oc": ("OC (agent-obstacle)", "min_obstacle_distance"),
    "pc": ("PC (agent-predator)", "min_predator_distance"),
}
"""Collision kind -> (column group title, row key of its minimum distance)."""


def safety_table(
    title: str,
    groups: list[tuple[str, dict[str, Any], str]],
    with_paper: bool = False,
) -> str:
    """Collisions per controller: count, rate with its Wilson interval, states and the
    minimum distance, one column group per ``(evaluation key, evaluation, kind)``."""
    if not groups:
        return ""
    labels: list[str] = []
    for _, ev, _ in groups:
        labels += [k for k in ev["rows"] if k not in labels]
    top = "".join(
        f"<th colspan='4'>{esc(SAFETY[kind][0])}: {esc(key)}</th>" for key, _, kind in groups
    )
    sub = "<th>count</th><th>rate (95% CI)</th><th>states</th><th>min distance</th>" * len(groups)
    paper_head = "<th rowspan='2'>paper IC / OC / PC rate</th>" if with_paper else ""
    body = []
    for label in labels:
        cells = []
        for _, ev, kind in groups:
            r = ev["rows"].get(label)
            if r is None:
                cells += ["-"] * 4
                continue
            cells += [
                num(r.get(f"{kind}_count")),
                with_bounds(rate_interval(r, kind), percent),
                num(states(r)),
                num(r.get(SAFETY[kind][1])),
            ]
        ptxt = ""
        if with_paper:
            p = paper.COLLISIONS.get(paper_name(label))
            ptxt = (
                "<td>" + (" / ".join(f"{p[c][1]:.2f}%" for c in ("ic", "oc", "pc")) if p else "-")
            ) + "</td>"
        row = next((ev["rows"][label] for _, ev, _ in groups if label in ev["rows"]), None)
        body.append(
            f"<tr><td>{row_name(label, row)}</td>"
            + "".join(f"<td>{c}</td>" for c in cells)
            + ptxt
            + "</tr>"
        )
    table = (
        f"<table><tr><th rowspan='2'>Model</th>{top}{paper_head}</tr><tr>{sub}</tr>"
        + "".join(body)
        + "</table>"
    )
    return html_block(title, table)


def _paper_ms(label: str) -> str:
    p = paper.STEP_MS.get(paper_name(label))
    return "-" if p is None else f"{p:g}"


def all_tables(
    loaded: Mapping[str, dict[str, Any]],
    timing_rows: list[dict[str, Any]] | None,
    sizes_rows: list[dict[str, Any]] | None,
) -> str:
    """The Tables section's content: flocking, collision, timing and size tables."""
    parts = []
    titles = {
        "basic": "Table I: basic flocking",
        "collision": "Table II: collision avoidance",
        "collision_n35": "Generalisation: collision avoidance, 35 agents",
        "basic3d": "3D basic flocking",
    }
    for key, title in titles.items():
        if key in loaded:
            parts.append(flocking_table(key, loaded[key], title))
            parts.append(seed_table(title, loaded[key]))
    table_iii = [
        (key, loaded[key], kind)
        for key, kind in (("collision", "ic"), ("obstacles", "oc"), ("predator", "pc"))
        if key in loaded
    ]
    parts.append(safety_table("Table III: collisions", table_iii, with_paper=True))
    if "collision_n35" in loaded:
        ev = loaded["collision_n35"]
        parts.append(
            safety_table("Generalisation: collisions, 35 agents", [("collision_n35", ev, "ic")])
        )
    if "obstacles_m10" in loaded:
        ev = loaded["obstacles_m10"]
        parts.append(
            safety_table(
                "Generalisation: collisions, 10 obstacles",
                [("obstacles_m10", ev, "ic"), ("obstacles_m10", ev, "oc")],
            )
        )
    if timing_rows:
        rows = "".join(
            f"<tr><td>{esc(t['label'])}</td><td>{t['step_ms']:.3f}</td>"
            f"<td>{_paper_ms(t['label'])}</td></tr>"
            for t in timing_rows
        )
        parts.append(
            html_block(
                "Time per control step (one flock, ms)",
                f"<table><tr><th>Model</th><th>ours</th><th>paper</th></tr>{rows}</table>",
            )
        )
    if sizes_rows:
        rows = []
        for r in sizes_rows:
            head = f"<tr><td>{r['agents']}</td><td>{esc(r['controller'])}</td>"
            if "skipped" in r:
                rows.append(f"{head}<td colspan='7'>skipped: {esc(r['skipped'])}</td></tr>")
                continue
            rows.append(
                f"{head}<td>{r['runs']}</td><td>{num(r['final_diameter_mean'])}</td>"
                f"<td>{num(r['final_vc_mean'])}</td><td>{num(r['ic_rate'], rate=True)}</td>"
                f"{components_cell(r)}<td>{r['step_ms']:.3f}</td></tr>"
            )
        parts.append(
            html_block(
                "Flock size (basic flocking): metrics and ms per control step",
                "<table><tr><th>Agents</th><th>Model</th><th>Runs</th><th>Diameter</th>"
                "<th>VC</th><th>IC rate</th><th>Components</th><th>ms / step</th></tr>"
                + "".join(rows)
                + "</table>",
            )
        )
    return "".join(parts)
