"""The paper's claims, each judged PASS or FAIL on our evaluations with its sample size
and a 95% interval of the quantity it tests.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuroflock.controllers.dnc import ENSEMBLE_SEP
from neuroflock.controllers.safety import SAFETY_SEP
from neuroflock.learning import catalogue
from neuroflock.workflows import paper
from neuroflock.workflows.report.cells import bounds, d4, d5, esc, num, pct, percent, with_bounds
from neuroflock.workflows.report.intervals import (
    fig5_interval,
    finite,
    mean_interval,
    rate_interval,
    relative_difference,
    states,
)

DNC_NAMES = ("DNC-DNN", "DNC-LSTM")
"""The paper's names of the learned controllers, in its table order."""
_SET_MODEL = re.compile(r"-(?:set|message)(?![a-z0-9])")
"""A set or message model's label (``dnc-basic-set``, ``dnc-basic-set-s1``,
``dnc-predator-message``): ours, not the paper's."""
TABLE_I_TOLERANCE = 0.10
"""Table I's claim: a DNC's final diameter within this fraction of CMPC's."""
REFERENCES = {"basic": "CMPC", "collision": "DMPC"}
"""Per evaluation, the controller its claim compares the DNCs with (Tables I and II)."""


def paper_name(label: str) -> str:
    """Map our controller labels to the paper's row names (dnc-...-dnn -> DNC-DNN); a
    filtered row (``NAME@cbf``) and a set model's row (#27) are ours, not the paper's,
    and keep their labels."""
    if SAFETY_SEP in label or _SET_MODEL.search(label):
        return label
    if label == "cmpc":
        return "CMPC"
    if label == "dmpc":
        return "DMPC"
    if label == "reynolds":
        return "Reynolds"
    if label.startswith("dnc"):
        return "DNC-LSTM" if "lstm" in label else "DNC-DNN"
    return label


# --- claims ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims and whether our runs support it.

    ``passed`` judges the point estimates (``detail``), as the paper's tables do;
    ``interval`` gives the 95% interval(s) of the quantity tested and ``n`` its sample
    size (``unit``: what is counted). ``settled`` is True when the interval lies wholly
    on the verdict's side of the claim's threshold, False when it reaches across it
    (more runs could flip the verdict), None when that cannot be judged (no interval,
    or a claim of zero events).
    """

    text: str
    passed: bool
    detail: str
    interval: str = ""
    n: int | None = None
    unit: str = ""
    settled: bool | None = None


def load_evaluation(folder: Path) -> dict[str, Any]:
    """An evaluation folder's ``evaluation.json`` (rows and stats per controller)."""
    return json.loads((folder / "evaluation.json").read_text())


def _rows_by_paper_name(ev: dict[str, Any]) -> dict[str, list[tuple[str, dict[str, Any]]]]:
    out: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for label, row in ev["rows"].items():
        out.setdefault(paper_name(label), []).append((label, row))
    return out


def _table_i_claim(ev: dict[str, Any], label: str, ref_label: str) -> Claim:
    r, ref = ev["rows"][label], ev["rows"][ref_label]
    d_ref = ref["final_diameter_mean"]
    err = (r["final_diameter_mean"] - d_ref) / d_ref
    rel = relative_difference(ev, label, ref_label, "final_diameter")
    passed = abs(err) <= TABLE_I_TOLERANCE
    tol = TABLE_I_TOLERANCE
    settled = None
    if rel.known:
        inside = -tol <= rel.lo and rel.hi <= tol
        outside = rel.lo > tol or rel.hi < -tol
        settled = inside if passed else outside
    ours, theirs = mean_interval(r, "final_diameter"), mean_interval(ref, "final_diameter")
    # The percentage the table shows (the same estimate; err when no interval exists).
    shown = rel.value if math.isfinite(rel.value) else err
    return Claim(
        f"Table I: {label} final diameter within 10% of CMPC's",
        passed,
        f"{num(r['final_diameter_mean'])} vs CMPC {num(d_ref)} ({pct(shown)})",
        f"difference {bounds(rel, pct)} ({rel.method}); diameters {bounds(ours)} vs "
        f"CMPC {bounds(theirs)}",
        rel.n if rel.n is not None else r.get("runs"),
        "runs per controller" + (", paired" if rel.method == "paired t" else ""),
        settled,
    )


def our_dmpc(config: Mapping[str, Any]) -> str:
    """Our DMPC's neighbourhood in words, from the ``[dmpc]`` table of its evaluation
    ``config.toml`` ('' when not recorded): the difference from the paper's DMPC that
    matters for Table II (docs/mpc.md: with the 5 nearest alone agents collide)."""
    n, radius = config.get("neighbors"), config.get("sensing_radius")
    if not isinstance(n, int):
        return ""
    if finite(radius) and radius > 0:
        return f"every agent within {radius:g}, the {n} nearest always"
    return f"the {n} nearest only"


PAPER_DMPC_NOTE = "the paper's DMPC fragmented in collision avoidance (its Fig. 3b and Table II)"
"""What the paper says of its DMPC where ours differs (no fragmentation here)."""


def _table_ii_claim(ev: dict[str, Any], label: str, ref_label: str, which: str = "") -> Claim:
    """DNC ``label`` against our DMPC ``ref_label`` flown from the same initial states;
    ``which``: our DMPC's neighbourhood (:func:`our_dmpc`)."""
    r, dm = ev["rows"][label], ev["rows"][ref_label]
    ok = (
        r["final_diameter_mean"] < dm["final_diameter_mean"]
        and r["final_vc_mean"] < dm["final_vc_mean"]
    )
    d = relative_difference(ev, label, ref_label, "final_diameter")
    v = relative_difference(ev, label, ref_label, "final_vc")
    settled = None
    if d.known and v.known:
        settled = (d.hi < 0 and v.hi < 0) if ok else (d.lo > 0 or v.lo > 0)
    # The percentages the table shows.
    rel_d, rel_v = d.value, v.value
    ours = f"our DMPC ({which})" if which else "our DMPC"
    return Claim(
        f"Table II: {label} beats our DMPC (smaller diameter and VC, same initial states)",
        ok,
        f"diameter {num(r['final_diameter_mean'])} vs {num(dm['final_diameter_mean'])} "
        f"({pct(rel_d)}), VC {num(r['final_vc_mean'])} vs {num(dm['final_vc_mean'])} "
        f"({pct(rel_v)}); {ours} ends in {num(dm.get('components_final_mean'))} "
        f"connected groups with {num(dm.get('ic_count'))} colliding states, where "
        f"{PAPER_DMPC_NOTE}",
        f"diameter difference {bounds(d, pct)}, VC difference {bounds(v, pct)} ({d.method})",
        d.n if d.n is not None else r.get("runs"),
        "runs per controller" + (", paired" if d.method == "paired t" else ""),
        settled,
    )


def _table_ii_paper_claim(ev: dict[str, Any], label: str) -> Claim | None:
    """DNC ``label`` against the paper's DMPC figures of Table II (the comparison the
    paper made; its DMPC flew other initial states, so only our side has an interval)."""
    p = paper.FLOCKING.get("collision", {}).get("DMPC")
    if not p:
        return None
    r = ev["rows"][label]
    d_ours, v_ours = mean_interval(r, "final_diameter"), mean_interval(r, "final_vc")
    ok = r["final_diameter_mean"] < p[0] and r["final_vc_mean"] < p[2]
    settled = None
    if d_ours.known and v_ours.known:
        below = d_ours.hi < p[0] and v_ours.hi < p[2]
        settled = below if ok else (d_ours.lo > p[0] or v_ours.lo > p[2])
    return Claim(
        f"Table II: {label} beats the paper's DMPC figures (smaller diameter and VC than "
        "its Table II)",
        ok,
        f"diameter {num(r['final_diameter_mean'])} vs the paper's DMPC {num(p[0])}, VC "
        f"{num(r['final_vc_mean'])} vs {num(p[2])}",
        f"ours: diameter {bounds(d_ours)}, VC {bounds(v_ours)} (t); the paper's figures as printed",
        r.get("runs"),
        "runs (ours; the paper's DMPC flew its own initial states)",
        settled,
    )


def _zero_ic_claim(label: str, r: dict[str, Any], title: str) -> Claim:
    iv = rate_interval(r, "ic")
    count = r.get("ic_count")
    return Claim(
        f"{label} has zero inter-agent collisions, {title}",
        count == 0,
        f"IC {num(count)} (min distance {num(r.get('min_distance'))})",
        f"IC rate {with_bounds(iv, percent)} ({iv.method}, per state)",
        states(r),
        "states (runs x control steps)",
        # Zero observed events leave a rate below the interval's upper end, never a
        # proof of zero; an observed collision is a settled FAIL.
        None if count == 0 else isinstance(count, int),
    )


def _rate_claim(key_rate: str, label: str, r: dict[str, Any], dm: dict[str, Any]) -> Claim:
    kind = key_rate[:2]
    ours, theirs = rate_interval(r, kind), rate_interval(dm, kind)
    ok = r[key_rate] < dm[key_rate]
    settled = None
    if ours.known and theirs.known:
        # Non-overlapping intervals: a conservative reading of "below".
        settled = ours.hi < theirs.lo if ok else ours.lo > theirs.hi
    p = paper.COLLISIONS.get("DMPC", {}).get(kind)
    beside = f" (the paper's DMPC: {p[1]:.2f}%)" if p else ""
    return Claim(
        f"Table III: {label} {kind.upper()} rate below our DMPC's",
        ok,
        f"{percent(r[key_rate])} vs our DMPC {percent(dm[key_rate])}{beside}",
        f"{bounds(ours, percent)} vs our DMPC {bounds(theirs, percent)} (Wilson, per state)",
        states(r),
        "states (runs x control steps)",
        settled,
    )


Pick = Callable[[str, dict[str, list[tuple[str, dict[str, Any]]]]], list[str]]
"""Which DNC rows of an evaluation a claim is judged for: ``pick(key, rows by paper
name)`` -> labels."""


def paper_pick(key: str, rs: dict[str, list[tuple[str, dict[str, Any]]]]) -> list[str]:
    """The paper-style DNCs (its DNN and LSTM rows), in its table order."""
    return [label for name in DNC_NAMES for label, _ in rs.get(name, [])]


def recommended_label(scenario: str) -> str:
    """The row label of ``scenario``'s recommended model (catalogue), an ensemble's its
    members joined (``dnc-A+B+C``, as evaluate labels it); '' when none is."""
    name = catalogue.RECOMMENDED.get(scenario)
    if name is None:
        return ""
    return "dnc-" + ENSEMBLE_SEP.join(catalogue.ensemble_members(name) or (name,))


def evaluation_scenario(key: str) -> str:
    """The scenario of an evaluation key (``collision_n35`` -> ``collision``)."""
    return key.split("_", 1)[0]


def recommended_pick(key: str, rs: dict[str, list[tuple[str, dict[str, Any]]]]) -> list[str]:
    """The recommended model's row of the evaluation's scenario, when it flew there."""
    want = recommended_label(evaluation_scenario(key))
    return [label for ls in rs.values() for label, _ in ls if want and label == want]


def claims(
    evals: dict[str, dict[str, Any]],
    dmpc: Mapping[str, str] | None = None,
    pick: Pick = paper_pick,
) -> list[Claim]:
    """PASS/FAIL for each of the paper's claims that the evaluations cover, judged for
    the DNC rows ``pick`` names (the paper-style DNCs by default).

    ``dmpc``: evaluation key -> our DMPC's neighbourhood in words (:func:`our_dmpc`),
    named in the claims against it. Every DNC of Table II is compared with our DMPC
    (same initial states) and with the paper's DMPC figures: the two DMPCs differ.
    """
    return [c for _, c in topical_claims(evals, dmpc, pick)]


def topical_claims(
    evals: dict[str, dict[str, Any]],
    dmpc: Mapping[str, str] | None = None,
    pick: Pick = paper_pick,
) -> list[tuple[str, Claim]]:
    """:func:`claims` with each claim's topic: the claim without the model it is
    judged for (what pairs a paper-style claim with the recommended model's)."""
    result: list[tuple[str, Claim]] = []

    def rows(key: str) -> dict[str, list[tuple[str, dict[str, Any]]]]:
        return _rows_by_paper_name(evals[key]) if key in evals else {}

    basic, col = rows("basic"), rows("collision")
    if "CMPC" in basic:
        ref_label = basic["CMPC"][0][0]
        for label in pick("basic", basic):
            claim = _table_i_claim(evals["basic"], label, ref_label)
            result.append(("Table I: final diameter within 10% of CMPC's", claim))
    if "DMPC" in col:
        ref_label = col["DMPC"][0][0]
        for label in pick("collision", col):
            which = (dmpc or {}).get("collision", "")
            claim = _table_ii_claim(evals["collision"], label, ref_label, which)
            result.append(("Table II: beats our DMPC (diameter and VC)", claim))
    for label in pick("collision", col):
        paper_claim = _table_ii_paper_claim(evals["collision"], label)
        if paper_claim is not None:
            result.append(("Table II: beats the paper's DMPC figures", paper_claim))
    for key, title in (
        ("collision", "30 agents"),
        ("collision_n35", "35 agents (generalisation)"),
        ("obstacles_m10", "10 obstacles (generalisation)"),
    ):
        rs = rows(key)
        for label in pick(key, rs):
            r = evals[key]["rows"][label]
            result.append(
                (f"zero inter-agent collisions, {title}", _zero_ic_claim(label, r, title))
            )
    for key, rate in (("obstacles", "oc_rate"), ("predator", "pc_rate")):
        rs = rows(key)
        if "DMPC" not in rs:
            continue
        dm = rs["DMPC"][0][1]
        for label in pick(key, rs):
            r = evals[key]["rows"][label]
            topic = f"Table III: {rate[:2].upper()} rate below our DMPC's"
            result.append((topic, _rate_claim(rate, label, r, dm)))
    return result


@dataclass(frozen=True)
class ClaimPair:
    """One of the paper's claims judged twice: for the paper-style models (the
    reproduction) and for the scenario's recommended model (what a user gets)."""

    topic: str
    paper: tuple[Claim, ...]
    recommended: Claim | None
    """None: the recommended model did not fly this evaluation."""


def claim_pairs(
    evals: dict[str, dict[str, Any]],
    dmpc: Mapping[str, str] | None = None,
    extra: tuple[Claim, ...] = (),
) -> list[ClaimPair]:
    """Every claim topic the evaluations cover, its paper-style verdicts beside the
    recommended model's; ``extra``: paper-style claims of their own rows (Fig. 5)."""
    paper_side = topical_claims(evals, dmpc, paper_pick)
    ours = dict(topical_claims(evals, dmpc, recommended_pick))
    topics = list(dict.fromkeys(t for t, _ in paper_side))
    topics += [t for t in ours if t not in topics]
    pairs = [ClaimPair(t, tuple(c for u, c in paper_side if u == t), ours.get(t)) for t in topics]
    return pairs + [ClaimPair(c.text, (c,), None) for c in extra]


def _verdict_cell(cl: tuple[Claim, ...]) -> str:
    if not cl:
        return "<td>not flown</td>"
    items = []
    for c in cl:
        cls, word = ("pass", "PASS") if c.passed else ("fail", "FAIL")
        label = c.text.split(": ", 1)[-1].split(" ", 1)[0]
        items.append(f'<span class="{cls}">{word}</span> {esc(label)}: {esc(c.detail)}')
    return "<td>" + "<br>".join(items) + "</td>"


def pairs_table(pairs: list[ClaimPair]) -> str:
    """The side-by-side claims table (HTML), with each column's PASS count."""
    if not pairs:
        return ""
    paper = [c for p in pairs for c in p.paper]
    ours = [p.recommended for p in pairs if p.recommended is not None]
    head = (
        "<tr><th>claim</th><th>paper-style models (the reproduction): "
        f"{sum(c.passed for c in paper)} of {len(paper)} PASS</th><th>recommended model "
        f"(what a user gets): {sum(c.passed for c in ours)} of {len(ours)} PASS</th></tr>"
    )
    body = "".join(
        f"<tr><td>{esc(p.topic)}</td>{_verdict_cell(p.paper)}"
        f"{_verdict_cell((p.recommended,) if p.recommended else ())}</tr>"
        for p in pairs
    )
    return f"<table class='claims-pairs'>{head}{body}</table>"


def fig5_claim(table: dict[str, dict[str, Any]], runs: int | None = None) -> Claim | None:
    """Section V: the DNC's point-vs-quadrotor differences stay closer to zero than CMPC's.

    ``runs``: runs per controller and plant when the table does not record them.
    """
    cmpc = table.get("cmpc")
    dncs = [(k, v) for k, v in table.items() if k.startswith("dnc")]
    if cmpc is None or not dncs:
        return None
    label, d = dncs[0]
    ivs = {
        (who, key): fig5_interval(entry, key)
        for who, entry in (("dnc", d), ("cmpc", cmpc))
        for key in ("mean_abs_delta_d", "mean_abs_delta_vc")
    }
    # The bias-corrected estimates where fig5.json has them (else the plug-in values).
    ok = all(
        ivs["dnc", k].value < ivs["cmpc", k].value
        for k in ("mean_abs_delta_d", "mean_abs_delta_vc")
    )
    settled = None
    known = all(iv.known for iv in ivs.values())
    if known:
        below = [
            ivs["dnc", k].hi < ivs["cmpc", k].lo for k in ("mean_abs_delta_d", "mean_abs_delta_vc")
        ]
        above = [
            ivs["dnc", k].lo > ivs["cmpc", k].hi for k in ("mean_abs_delta_d", "mean_abs_delta_vc")
        ]
        settled = all(below) if ok else any(above)
        interval = (
            f"mean |Delta D| {bounds(ivs['dnc', 'mean_abs_delta_d'], d4)} vs CMPC "
            f"{bounds(ivs['cmpc', 'mean_abs_delta_d'], d4)}, mean |Delta VC| "
            f"{bounds(ivs['dnc', 'mean_abs_delta_vc'], d5)} vs CMPC "
            f"{bounds(ivs['cmpc', 'mean_abs_delta_vc'], d5)} (bias-corrected, basic "
            "bootstrap over runs)"
        )
    else:
        interval = "not recorded (this fig5.json predates bias-corrected intervals: rerun Fig. 5)"
    which = "bias-corrected " if known else ""
    n = ivs["dnc", "mean_abs_delta_d"].n or runs
    return Claim(
        f"Fig. 5: {label} on quadrotors stays closer to its point-mass flock than CMPC",
        ok,
        f"{which}mean |Delta D| {d4(ivs['dnc', 'mean_abs_delta_d'].value)} vs CMPC "
        f"{d4(ivs['cmpc', 'mean_abs_delta_d'].value)}, mean |Delta VC| "
        f"{d5(ivs['dnc', 'mean_abs_delta_vc'].value)} vs CMPC "
        f"{d5(ivs['cmpc', 'mean_abs_delta_vc'].value)}",
        interval,
        n,
        "runs per controller and plant, paired",
        settled,
    )


def claim_item(c: Claim) -> str:
    cls = "pass" if c.passed else "fail"
    n = f"n = {c.n} {c.unit}" if c.n is not None else "n not recorded"
    note = ""
    if c.settled is False:
        note = (
            ' <span class="unsettled">Not settled: the 95% interval reaches across the '
            "claim's threshold, so more runs could flip this verdict.</span>"
        )
    # Spans keep the cited numbers apart from the fixed wording (tests check that each
    # cited number appears in a table).
    return (
        f'<li class="claim"><span class="{cls}">{"PASS" if c.passed else "FAIL"}</span> '
        f'{esc(c.text)}: <span class="evidence">{esc(c.detail)}</span>. 95% interval: '
        f'<span class="interval">{esc(c.interval)}</span>. <span class="n">{esc(n)}</span>.'
        f"{note}</li>"
    )


def legend(cl: list[Claim]) -> str:
    passed = sum(c.passed for c in cl)
    unsettled = sum(c.settled is False for c in cl)
    count = (
        f"<p><strong>{passed} of {len(cl)} claims PASS</strong>"
        + (f" ({unsettled} not settled at this sample size)" if unsettled else "")
        + ".</p>"
        if cl
        else ""
    )
    return count + (
        "<ul class='legend'>"
        '<li><span class="pass">PASS</span>: our point estimates meet the claim\'s '
        "condition (e.g. a DNC's mean final diameter within 10% of CMPC's). "
        '<span class="fail">FAIL</span>: they do not. A PASS says our runs agree with the '
        "paper on that comparison, not that the paper's numbers were reproduced.</li>"
        "<li>Each claim line gives its sample size n and a 95% interval of the quantity "
        "it tests; 'not settled' marks a verdict whose interval reaches across the "
        "threshold.</li>"
        "<li>Intervals: Student t from the per-run mean, SD and number of runs (paired over "
        "the shared initial states for differences between controllers); Wilson for "
        "collision rates per state (states of one run are correlated, so these are too "
        "narrow); bias-corrected basic bootstrap over runs for Fig. 5.</li>"
        "</ul>"
    )
