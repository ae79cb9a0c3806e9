"""A self-contained HTML report: our numbers beside the paper's, PASS/FAIL per claim.

The report is built only from files on disk (each evaluation folder's
``evaluation.json``, figures and animations), so it can be rebuilt at any time
(``neuroflock reproduce`` does it as its last stage). Images and animations are
embedded as base64 data URIs: ``index.html`` is one file that opens anywhere.
"""

from __future__ import annotations

import base64
import html
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.io import write_text
from neuroflock.core.version import __version__
from neuroflock.workflows import paper


def paper_name(label: str) -> str:
    """Map our controller labels to the paper's row names (dnc-...-dnn -> DNC-DNN)."""
    if label == "cmpc":
        return "CMPC"
    if label == "dmpc":
        return "DMPC"
    if label == "reynolds":
        return "Reynolds"
    if label.startswith("dnc"):
        return "DNC-LSTM" if "lstm" in label else "DNC-DNN"
    return label


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims and whether our runs support it."""

    text: str
    passed: bool
    detail: str


def load_evaluation(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "evaluation.json").read_text())


def _rows_by_paper_name(ev: dict[str, Any]) -> dict[str, list[tuple[str, dict[str, Any]]]]:
    out: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for label, row in ev["rows"].items():
        out.setdefault(paper_name(label), []).append((label, row))
    return out


def claims(evals: dict[str, dict[str, Any]]) -> list[Claim]:
    """PASS/FAIL for each of the paper's claims that the evaluations cover."""
    result: list[Claim] = []

    def rows(key: str) -> dict[str, list[tuple[str, dict[str, Any]]]]:
        return _rows_by_paper_name(evals[key]) if key in evals else {}

    basic, col = rows("basic"), rows("collision")
    if "CMPC" in basic:
        ref = basic["CMPC"][0][1]["final_diameter_mean"]
        for name in ("DNC-DNN", "DNC-LSTM"):
            for label, r in basic.get(name, []):
                err = abs(r["final_diameter_mean"] - ref) / ref
                result.append(
                    Claim(
                        f"Table I: {label} final diameter within 10% of CMPC's",
                        err <= 0.10,
                        f"{r['final_diameter_mean']:.3f} vs CMPC {ref:.3f} ({100 * err:.1f}%)",
                    )
                )
    if "DMPC" in col:
        dm = col["DMPC"][0][1]
        for name in ("DNC-DNN", "DNC-LSTM"):
            for label, r in col.get(name, []):
                ok = (
                    r["final_diameter_mean"] < dm["final_diameter_mean"]
                    and r["final_vc_mean"] < dm["final_vc_mean"]
                )
                result.append(
                    Claim(
                        f"Table II: {label} beats DMPC (smaller diameter and VC)",
                        ok,
                        f"diameter {r['final_diameter_mean']:.3f} vs "
                        f"{dm['final_diameter_mean']:.3f}, "
                        f"VC {r['final_vc_mean']:.4f} vs {dm['final_vc_mean']:.4f}",
                    )
                )
    for key, title in (
        ("collision", "30 agents"),
        ("collision_n35", "35 agents (generalisation)"),
        ("obstacles_m10", "10 obstacles (generalisation)"),
    ):
        for name in ("DNC-DNN", "DNC-LSTM"):
            for label, r in rows(key).get(name, []):
                result.append(
                    Claim(
                        f"{label} has zero inter-agent collisions, {title}",
                        r["ic_count"] == 0,
                        f"IC {r['ic_count']} (min distance {r['min_distance']:.3f})",
                    )
                )
    for key, rate in (("obstacles", "oc_rate"), ("predator", "pc_rate")):
        rs = rows(key)
        if "DMPC" not in rs:
            continue
        dm = rs["DMPC"][0][1][rate]
        for name in ("DNC-DNN", "DNC-LSTM"):
            for label, r in rs.get(name, []):
                result.append(
                    Claim(
                        f"Table III: {label} {rate[:2].upper()} rate below DMPC's",
                        r[rate] < dm,
                        f"{100 * r[rate]:.2f}% vs DMPC {100 * dm:.2f}%",
                    )
                )
    return result


def fig5_claim(table: dict[str, dict[str, Any]]) -> Claim | None:
    """Section V: the DNC's point-vs-quadrotor differences stay closer to zero than CMPC's."""
    cmpc = table.get("cmpc")
    dncs = [(k, v) for k, v in table.items() if k.startswith("dnc")]
    if cmpc is None or not dncs:
        return None
    label, d = dncs[0]
    ok = (
        d["mean_abs_delta_d"] < cmpc["mean_abs_delta_d"]
        and d["mean_abs_delta_vc"] < cmpc["mean_abs_delta_vc"]
    )
    return Claim(
        f"Fig. 5: {label} on quadrotors stays closer to its point-mass flock than CMPC",
        ok,
        f"mean |Delta D| {d['mean_abs_delta_d']:.4f} vs CMPC {cmpc['mean_abs_delta_d']:.4f}, "
        f"mean |Delta VC| {d['mean_abs_delta_vc']:.5f} vs CMPC {cmpc['mean_abs_delta_vc']:.5f}",
    )


def _fig5_section(folder: Path, table: dict[str, dict[str, Any]]) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{v['mean_abs_delta_d']:.4f}</td>"
        f"<td>{v['mean_abs_delta_vc']:.5f}</td><td>{v['final_diameter_point']:.3f}</td>"
        f"<td>{v['final_diameter_quad']:.3f}</td><td>{v['ic_count_point']}</td>"
        f"<td>{v['ic_count_quad']}</td></tr>"
        for k, v in table.items()
    )
    return (
        "<h3>Fig. 5: 3D point masses vs quadrotors (signed Delta D(t), Delta VC(t))</h3>"
        + _img(folder / "fig5.png", "Fig. 5")
        + "<table><tr><th>Controller</th><th>mean |Delta D|</th><th>mean |Delta VC|</th>"
        "<th>D point</th><th>D quad</th><th>IC point</th><th>IC quad</th></tr>" + rows + "</table>"
    )


def _img(path: Path, alt: str) -> str:
    if not path.exists():
        return f"<p><em>missing: {html.escape(path.name)}</em></p>"
    mime = {"png": "image/png", "gif": "image/gif", "svg": "image/svg+xml"}[path.suffix[1:]]
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:{mime};base64,{data}">'


def _num(v: Any, rate: bool = False) -> str:
    if v is None:
        return "-"
    if rate:
        return f"{100 * v:.2f}%"
    return str(v) if isinstance(v, int) else f"{v:.4f}"


def _flocking_table(key: str, ev: dict[str, Any], title: str) -> str:
    ref = paper.FLOCKING.get(key.split("_")[0], {})
    head = (
        "<tr><th>Model</th><th>diameter</th><th>SD</th><th>VC</th><th>SD</th>"
        "<th>95% CI diameter</th><th>IC</th><th>components</th><th>ms/step</th>"
        "<th>paper diameter</th><th>paper VC</th><th>diameter ratio</th></tr>"
    )
    body = []
    for label, r in ev["rows"].items():
        ci = ev["stats"]["means"].get(label, {}).get("final_diameter", {})
        p = ref.get(paper_name(label))
        ratio = f"{r['final_diameter_mean'] / p[0]:.3f}" if p else "-"
        body.append(
            f"<tr><td>{html.escape(label)}</td><td>{_num(r['final_diameter_mean'])}</td>"
            f"<td>{_num(r['final_diameter_sd'])}</td><td>{_num(r['final_vc_mean'])}</td>"
            f"<td>{_num(r['final_vc_sd'])}</td>"
            f"<td>[{_num(ci.get('ci95_lo'))}, {_num(ci.get('ci95_hi'))}]</td>"
            f"<td>{r['ic_count']}</td><td>{_num(r['components_final_mean'])}</td>"
            f"<td>{_num(r.get('step_ms'))}</td>"
            f"<td>{_num(p[0]) if p else '-'} &plusmn; {_num(p[1]) if p else '-'}</td>"
            f"<td>{_num(p[2]) if p else '-'}</td><td>{ratio}</td></tr>"
        )
    return f"<h3>{html.escape(title)}</h3><table>{head}{''.join(body)}</table>"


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
        if m:
            groups.setdefault(m.group("model"), []).append(row)
    return {k: v for k, v in groups.items() if len(v) > 1}


def _seed_table(title: str, ev: dict[str, Any]) -> str:
    """Mean and SD over training seeds of each seeded DNC's row ('' if none)."""
    groups = seed_groups(ev["rows"])
    if not groups:
        return ""
    head = "<tr><th>Model</th><th>seeds</th>" + "".join(
        f"<th>{html.escape(name)}: mean</th><th>SD</th>" for _, name in SEED_METRICS
    )
    body = []
    for label, rows in groups.items():
        cells = []
        for key, _ in SEED_METRICS:
            v = np.array([float(r[key]) for r in rows])
            cells.append(f"<td>{_num(v.mean(), rate=key == 'ic_rate')}</td>")
            cells.append(f"<td>{_num(v.std(ddof=1), rate=key == 'ic_rate')}</td>")
        body.append(f"<tr><td>{html.escape(label)}</td><td>{len(rows)}</td>{''.join(cells)}</tr>")
    return (
        f"<h3>{html.escape(title)}: across training seeds</h3><table>{head}</tr>"
        f"{''.join(body)}</table>"
    )


def _collision_table(evals: dict[str, dict[str, Any]]) -> str:
    head = (
        "<tr><th>Model</th><th>IC count</th><th>IC rate</th><th>OC count</th>"
        "<th>OC rate</th><th>PC count</th><th>PC rate</th><th>paper IC / OC / PC rate</th></tr>"
    )
    labels: list[str] = []
    for key in ("collision", "obstacles", "predator"):
        labels += [k for k in evals.get(key, {}).get("rows", {}) if k not in labels]
    body = []
    for label in labels:
        cells = []
        for key, c in (("collision", "ic"), ("obstacles", "oc"), ("predator", "pc")):
            r = evals.get(key, {}).get("rows", {}).get(label)
            cells += [_num(r[f"{c}_count"]) if r else "-", _num(r[f"{c}_rate"], True) if r else "-"]
        p = paper.COLLISIONS.get(paper_name(label))
        ptxt = " / ".join(f"{p[c][1]:.2f}%" for c in ("ic", "oc", "pc")) if p else "-"
        body.append(
            f"<tr><td>{html.escape(label)}</td>"
            + "".join(f"<td>{c}</td>" for c in cells)
            + f"<td>{ptxt}</td></tr>"
        )
    return f"<h3>Table III: collisions</h3><table>{head}{''.join(body)}</table>"


CSS = """body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;
text-align:right}th{background:#eee}td:first-child{text-align:left}img{max-width:100%}
.pass{color:#060;font-weight:bold}.fail{color:#b00;font-weight:bold}
.anims img{width:300px;margin:4px}"""


def write_report(
    root: str | Path,
    evals: dict[str, Path],
    *,
    profile: str,
    notes: list[str] | None = None,
    timing_rows: list[dict[str, Any]] | None = None,
    sizes_rows: list[dict[str, Any]] | None = None,
) -> Path:
    """Write ``root/index.html`` from the evaluation folders ``evals`` (key -> folder).

    Keys: ``basic``, ``collision``, ``obstacles``, ``predator``, ``collision_n35``,
    ``obstacles_m10``, ``basic3d`` (any subset); ``fig5`` is a folder of
    :func:`~neuroflock.workflows.compare_plants.compare_plants`.
    """
    root = Path(root)
    evals = dict(evals)
    fig5 = evals.pop("fig5", None)
    loaded = {k: load_evaluation(p) for k, p in evals.items()}
    parts = [
        f"<h1>neuroflock report ({html.escape(profile)} profile)</h1>",
        f"<p>neuroflock {__version__}. Every number below is recomputed from this run's "
        "stored trajectories; the paper's numbers are from its Tables I-III.</p>",
    ]
    cl = claims(loaded)
    fig5_table = json.loads((fig5 / "fig5.json").read_text())["table"] if fig5 else {}
    c5 = fig5_claim(fig5_table)
    cl += [c5] if c5 is not None else []
    parts.append("<h2>The paper's claims</h2><ul>")
    for c in cl:
        cls = "pass" if c.passed else "fail"
        parts.append(
            f'<li><span class="{cls}">{"PASS" if c.passed else "FAIL"}</span> '
            f"{html.escape(c.text)}: {html.escape(c.detail)}</li>"
        )
    parts.append("</ul>")
    parts.append("<h2>Tables</h2>")
    titles = {
        "basic": "Table I: basic flocking",
        "collision": "Table II: collision avoidance",
        "collision_n35": "Generalisation: collision avoidance, 35 agents",
        "basic3d": "3D basic flocking",
    }
    for key, title in titles.items():
        if key in loaded:
            parts.append(_flocking_table(key, loaded[key], title))
            parts.append(_seed_table(title, loaded[key]))
    if any(k in loaded for k in ("collision", "obstacles", "predator")):
        parts.append(_collision_table(loaded))
    for key in ("obstacles_m10",):
        if key in loaded:
            parts.append(
                "<h3>Generalisation: 10 obstacles</h3>"
                + _collision_table({"obstacles": loaded[key]})
            )
    if timing_rows:
        parts.append(
            "<h3>Time per control step (one flock, ms)</h3><table><tr><th>Model</th>"
            "<th>ours</th><th>paper</th></tr>"
        )
        for t in timing_rows:
            p = paper.STEP_MS.get(paper_name(t["label"]))
            parts.append(
                f"<tr><td>{html.escape(t['label'])}</td><td>{t['step_ms']:.3f}</td>"
                f"<td>{p if p is not None else '-'}</td></tr>"
            )
        parts.append("</table>")
    if sizes_rows:
        parts.append(
            "<h3>Flock size (basic flocking): metrics and ms per control step</h3>"
            "<table><tr><th>Agents</th><th>Model</th><th>Runs</th><th>Diameter</th>"
            "<th>VC</th><th>IC rate</th><th>Components</th><th>ms / step</th></tr>"
        )
        for r in sizes_rows:
            head = f"<tr><td>{r['agents']}</td><td>{html.escape(r['controller'])}</td>"
            if "skipped" in r:
                why = html.escape(r["skipped"])
                parts.append(f"{head}<td colspan='7'>skipped: {why}</td></tr>")
                continue
            parts.append(
                f"{head}<td>{r['runs']}</td><td>{_num(r['final_diameter_mean'])}</td>"
                f"<td>{_num(r['final_vc_mean'])}</td><td>{_num(r['ic_rate'], rate=True)}</td>"
                f"<td>{_num(r['components_final_mean'])}</td><td>{r['step_ms']:.3f}</td></tr>"
            )
        parts.append("</table>")
    parts.append("<h2>Figures</h2>")
    if fig5 is not None:
        parts.append(_fig5_section(fig5, fig5_table))
    for key, folder in evals.items():
        parts.append(f"<h3>Fig. 3 ({html.escape(key)}): diameter and VC over time</h3>")
        parts.append(_img(folder / "fig3_curves.png", f"Fig. 3 {key}"))
    parts.append("<h2>Animations (run 0, same initial state for every controller)</h2>")
    for key, folder in evals.items():
        parts.append(f"<h3>{html.escape(key)}</h3><div class='anims'>")
        for label in loaded[key]["rows"]:
            gif = folder / label / "animation.gif"
            if gif.exists():
                parts.append(
                    f"<figure style='display:inline-block'>{_img(gif, label)}"
                    f"<figcaption>{html.escape(label)}</figcaption></figure>"
                )
        parts.append("</div>")
    if notes:
        parts.append(
            "<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>"
        )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>neuroflock report</title>"
        f"<style>{CSS}</style></head><body>{''.join(parts)}</body></html>"
    )
    write_text(root / "index.html", page)
    return root / "index.html"
