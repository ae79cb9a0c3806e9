"""A self-contained HTML report: our numbers beside the paper's, PASS/FAIL per claim.

The report is built only from files on disk (each evaluation folder's
``evaluation.json`` and ``config.toml`` files, each model's ``model.json``, figures
and animations), so it can be rebuilt at any time (``neuroflock reproduce`` does it
as its last stage). Images and animations are embedded as base64 data URIs, and a
trajectory player (:mod:`neuroflock.workflows.player`) carries a few runs of every
controller in the page: ``index.html`` is one file that opens anywhere.

What makes it a page a reader can check:

- a header says which profile ran, which learned models were evaluated (shipped with
  the package or trained in this run, with their provenance), how many runs each
  evaluation flew from which seed, and what PASS and FAIL mean;
- every claim line gives its sample size and a 95% interval of the quantity it tests,
  and every number it cites also appears in a table on the page;
- a fragmented flock (more than one connected group at the end of some run) is
  flagged in its table row;
- no section or heading is left without content, and no heading repeats.

Intervals are computed from what the evaluation folders store: Student t intervals
from the per-run mean, SD and number of runs (paired over runs where the
evaluation stored the paired differences), Wilson intervals for collision rates over
states, and the bias-corrected bootstrap intervals ``compare_plants`` stores for Fig. 5.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.controllers.dnc import ENSEMBLE_SEP
from neuroflock.controllers.safety import SAFETY_SEP
from neuroflock.core.io import write_text
from neuroflock.core.version import __version__
from neuroflock.learning.modelio import resolve_model, shipped_root
from neuroflock.workflows import paper
from neuroflock.workflows.player import PLAYER_CSS, player_data, player_html

DNC_NAMES = ("DNC-DNN", "DNC-LSTM")
"""The paper's names of the learned controllers, in its table order."""
TABLE_I_TOLERANCE = 0.10
"""Table I's claim: a DNC's final diameter within this fraction of CMPC's."""
Z95 = 1.959963984540054
"""The standard normal quantile of 97.5% (two-sided 95% intervals)."""
REFERENCES = {"basic": "CMPC", "collision": "DMPC"}
"""Per evaluation, the controller its claim compares the DNCs with (Tables I and II)."""


def paper_name(label: str) -> str:
    """Map our controller labels to the paper's row names (dnc-...-dnn -> DNC-DNN); a
    filtered row (``NAME@cbf``) is ours, not the paper's, and keeps its label."""
    if SAFETY_SEP in label:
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


# --- intervals ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Interval:
    """An estimate with its two-sided 95% interval over ``n`` samples.

    NaN bounds mean the interval could not be computed (too few samples, or the
    evaluation stored too little); :attr:`known` says which.
    """

    value: float
    lo: float
    hi: float
    n: int | None
    method: str

    @property
    def known(self) -> bool:
        """Whether both bounds are finite numbers."""
        return math.isfinite(self.lo) and math.isfinite(self.hi)

    def scaled(self, factor: float) -> Interval:
        """The same interval times ``factor > 0`` (a relative difference)."""
        return Interval(
            self.value * factor, self.lo * factor, self.hi * factor, self.n, self.method
        )


NAN = float("nan")


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def t_interval(mean: Any, sd: Any, n: Any) -> Interval:
    """Student t 95% interval of a mean of ``n`` values from their population SD.

    ``sd`` is the ddof = 0 SD the metrics store; the sample SD is ``sd * sqrt(n / (n -
    1))``, so the standard error ``s / sqrt(n)`` is ``sd / sqrt(n - 1)``.
    """
    if not _finite(mean):
        return Interval(NAN, NAN, NAN, n if isinstance(n, int) else None, "t")
    if not (_finite(sd) and isinstance(n, int) and n >= 2):
        return Interval(float(mean), NAN, NAN, n if isinstance(n, int) else None, "t")
    from scipy.stats import t

    half = float(t.ppf(0.975, n - 1)) * float(sd) / math.sqrt(n - 1)
    return Interval(float(mean), float(mean) - half, float(mean) + half, n, "t")


def welch_interval(m1: Any, sd1: Any, n1: Any, m2: Any, sd2: Any, n2: Any) -> Interval:
    """Welch t 95% interval of ``m1 - m2`` for two independent means (population SDs).

    Used only where an evaluation stored no paired differences: pairing over the
    shared initial states would give a narrower interval.
    """
    if not (_finite(m1) and _finite(m2)):
        return Interval(NAN, NAN, NAN, None, "Welch t")
    diff = float(m1) - float(m2)
    ok = all(_finite(s) for s in (sd1, sd2)) and all(
        isinstance(n, int) and n >= 2 for n in (n1, n2)
    )
    if not ok:
        return Interval(diff, NAN, NAN, n1 if isinstance(n1, int) else None, "Welch t")
    from scipy.stats import t

    v1, v2 = float(sd1) ** 2 / (n1 - 1), float(sd2) ** 2 / (n2 - 1)  # squared std errors
    if v1 + v2 == 0:
        return Interval(diff, diff, diff, min(n1, n2), "Welch t")
    df = (v1 + v2) ** 2 / (v1**2 / (n1 - 1) + v2**2 / (n2 - 1))
    half = float(t.ppf(0.975, df)) * math.sqrt(v1 + v2)
    return Interval(diff, diff - half, diff + half, min(n1, n2), "Welch t")


def wilson_interval(k: Any, n: Any) -> Interval:
    """Wilson 95% interval of a rate of ``k`` events in ``n`` trials.

    Unlike the normal interval it stays inside [0, 1] and is not empty at k = 0, where
    its upper end is about 3.84 / (n + 3.84).
    """
    if not (isinstance(k, int) and isinstance(n, int) and n > 0 and 0 <= k <= n):
        return Interval(NAN, NAN, NAN, n if isinstance(n, int) else None, "Wilson")
    p = k / n
    z2 = Z95 * Z95
    den = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / den
    return Interval(p, max(0.0, centre - half), min(1.0, centre + half), n, "Wilson")


def mean_interval(row: Mapping[str, Any], key: str) -> Interval:
    """t interval of the mean of ``key`` (``final_diameter`` or ``final_vc``) of a row."""
    return t_interval(row.get(f"{key}_mean"), row.get(f"{key}_sd"), row.get("runs"))


def states(row: Mapping[str, Any]) -> int | None:
    """Closed-loop states a row's collision rates count: runs x control steps.

    Collisions exclude the initial state, so every run contributes ``control_steps``.
    """
    runs, steps = row.get("runs"), row.get("control_steps")
    if isinstance(runs, int) and isinstance(steps, int):
        return runs * steps
    return None


def rate_interval(row: Mapping[str, Any], kind: str) -> Interval:
    """Wilson interval of a row's ``kind`` (``ic``, ``oc``, ``pc``) rate per state.

    States of one run are not independent (collisions cluster in time), so this
    interval is narrower than one over runs would be; the header says so.
    """
    iv = wilson_interval(row.get(f"{kind}_count"), states(row))
    if not math.isfinite(iv.value) and _finite(row.get(f"{kind}_rate")):
        return Interval(float(row[f"{kind}_rate"]), NAN, NAN, None, "Wilson")
    return iv


def difference(ev: Mapping[str, Any], a: str, b: str, key: str) -> Interval:
    """Interval of mean ``key`` of controller ``a`` minus controller ``b``.

    Paired over runs (run i of both starts from the same state) when the evaluation
    stored the paired differences, as :func:`~neuroflock.workflows.evaluate.evaluate`
    does; else Welch's unpaired interval from the two rows.
    """
    paired = (ev.get("stats") or {}).get("paired") or {}
    sign = 1.0
    entry = (paired.get(f"{a} - {b}") or {}).get(key)
    if entry is None:
        entry, sign = (paired.get(f"{b} - {a}") or {}).get(key), -1.0
    if isinstance(entry, Mapping) and _finite(entry.get("mean")):
        iv = t_interval(sign * float(entry["mean"]), entry.get("sd"), entry.get("runs"))
        return Interval(iv.value, iv.lo, iv.hi, iv.n, "paired t")
    ra, rb = ev["rows"][a], ev["rows"][b]
    return welch_interval(
        ra.get(f"{key}_mean"),
        ra.get(f"{key}_sd"),
        ra.get("runs"),
        rb.get(f"{key}_mean"),
        rb.get(f"{key}_sd"),
        rb.get("runs"),
    )


def relative_difference(ev: Mapping[str, Any], a: str, b: str, key: str) -> Interval:
    """:func:`difference` as a fraction of ``b``'s mean (``b``'s own spread ignored)."""
    ref = ev["rows"][b].get(f"{key}_mean")
    iv = difference(ev, a, b, key)
    if not _finite(ref) or ref <= 0:
        return Interval(NAN, NAN, NAN, iv.n, iv.method)
    return iv.scaled(1.0 / float(ref))


# --- formatting --------------------------------------------------------------------------


def _num(v: Any, rate: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if rate:
        return f"{100 * v:.2f}%"
    return str(v) if isinstance(v, int) else f"{v:.4f}"


def _digits(v: float, digits: int) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def _bounds(iv: Interval, fmt: Callable[[float], str] | None = None) -> str:
    """``[lo, hi]`` of an interval in the format of its estimate, or '-' when unknown."""
    if not iv.known:
        return "-"
    f = fmt or _num
    return f"[{f(iv.lo)}, {f(iv.hi)}]"


def _pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:+.1f}%"


def _rate(v: float) -> str:
    return _num(v, rate=True)


def _with_bounds(iv: Interval, fmt: Callable[[float], str]) -> str:
    """``estimate [lo, hi]`` (just the estimate when the interval is unknown)."""
    if not math.isfinite(iv.value):
        return "-"
    return fmt(iv.value) + (f" {_bounds(iv, fmt)}" if iv.known else "")


def fragmented(row: Mapping[str, Any]) -> bool:
    """Whether some run of a row ended in more than one connected group of agents.

    Every run has at least one component, so a mean above 1 means some run had more.
    """
    c = row.get("components_final_mean")
    return _finite(c) and c > 1.0 + 1e-9


def _components_cell(row: Mapping[str, Any]) -> str:
    text = _num(row.get("components_final_mean"))
    if fragmented(row):
        text += (
            ' <span class="frag" title="at least one run ended in more than one '
            'connected group">fragmented</span>'
        )
    return f"<td>{text}</td>"


def _e(text: Any) -> str:
    return html.escape(str(text))


def _block(title: str, body: str, level: int = 3) -> str:
    """A heading with its content, or '' when there is no content: no empty headings."""
    if not body.strip():
        return ""
    return f"<h{level}>{_e(title)}</h{level}>{body}"


def _section(ident: str, title: str, body: str) -> str:
    """A ``<section>`` with an ``<h2>``, or '' without content: no empty sections."""
    if not body.strip():
        return ""
    return f'<section id="{ident}"><h2>{_e(title)}</h2>{body}</section>'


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
        f"{_num(r['final_diameter_mean'])} vs CMPC {_num(d_ref)} ({_pct(shown)})",
        f"difference {_bounds(rel, _pct)} ({rel.method}); diameters {_bounds(ours)} vs "
        f"CMPC {_bounds(theirs)}",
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
    if _finite(radius) and radius > 0:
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
        f"diameter {_num(r['final_diameter_mean'])} vs {_num(dm['final_diameter_mean'])} "
        f"({_pct(rel_d)}), VC {_num(r['final_vc_mean'])} vs {_num(dm['final_vc_mean'])} "
        f"({_pct(rel_v)}); {ours} ends in {_num(dm.get('components_final_mean'))} "
        f"connected groups with {_num(dm.get('ic_count'))} colliding states, where "
        f"{PAPER_DMPC_NOTE}",
        f"diameter difference {_bounds(d, _pct)}, VC difference {_bounds(v, _pct)} ({d.method})",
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
        f"diameter {_num(r['final_diameter_mean'])} vs the paper's DMPC {_num(p[0])}, VC "
        f"{_num(r['final_vc_mean'])} vs {_num(p[2])}",
        f"ours: diameter {_bounds(d_ours)}, VC {_bounds(v_ours)} (t); the paper's figures "
        "as printed",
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
        f"IC {_num(count)} (min distance {_num(r.get('min_distance'))})",
        f"IC rate {_with_bounds(iv, _rate)} ({iv.method}, per state)",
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
        f"{_rate(r[key_rate])} vs our DMPC {_rate(dm[key_rate])}{beside}",
        f"{_bounds(ours, _rate)} vs our DMPC {_bounds(theirs, _rate)} (Wilson, per state)",
        states(r),
        "states (runs x control steps)",
        settled,
    )


def claims(evals: dict[str, dict[str, Any]], dmpc: Mapping[str, str] | None = None) -> list[Claim]:
    """PASS/FAIL for each of the paper's claims that the evaluations cover.

    ``dmpc``: evaluation key -> our DMPC's neighbourhood in words (:func:`our_dmpc`),
    named in the claims against it. Every DNC of Table II is compared with our DMPC
    (same initial states) and with the paper's DMPC figures: the two DMPCs differ.
    """
    result: list[Claim] = []

    def rows(key: str) -> dict[str, list[tuple[str, dict[str, Any]]]]:
        return _rows_by_paper_name(evals[key]) if key in evals else {}

    basic, col = rows("basic"), rows("collision")
    if "CMPC" in basic:
        ref_label = basic["CMPC"][0][0]
        for name in DNC_NAMES:
            for label, _ in basic.get(name, []):
                result.append(_table_i_claim(evals["basic"], label, ref_label))
    if "DMPC" in col:
        ref_label = col["DMPC"][0][0]
        for name in DNC_NAMES:
            for label, _ in col.get(name, []):
                which = (dmpc or {}).get("collision", "")
                result.append(_table_ii_claim(evals["collision"], label, ref_label, which))
    for name in DNC_NAMES:
        for label, _ in col.get(name, []):
            paper_claim = _table_ii_paper_claim(evals["collision"], label)
            result += [paper_claim] if paper_claim is not None else []
    for key, title in (
        ("collision", "30 agents"),
        ("collision_n35", "35 agents (generalisation)"),
        ("obstacles_m10", "10 obstacles (generalisation)"),
    ):
        for name in DNC_NAMES:
            for label, r in rows(key).get(name, []):
                result.append(_zero_ic_claim(label, r, title))
    for key, rate in (("obstacles", "oc_rate"), ("predator", "pc_rate")):
        rs = rows(key)
        if "DMPC" not in rs:
            continue
        dm = rs["DMPC"][0][1]
        for name in DNC_NAMES:
            for label, r in rs.get(name, []):
                result.append(_rate_claim(rate, label, r, dm))
    return result


def _fig5_interval(entry: Mapping[str, Any], key: str) -> Interval:
    """The bias-corrected Fig. 5 mean with its stored bootstrap interval.

    ``KEY_corrected`` and ``KEY_ci95`` come from
    :func:`~neuroflock.workflows.compare_plants.mean_abs_estimate`. Older fig5.json
    files have no ``KEY_corrected`` (or no interval at all): their ``KEY_ci95`` was a
    percentile interval of the upward-biased plug-in, which could miss its own estimate,
    so it is not shown; the estimate is then the plug-in value and the bounds unknown.
    """
    ci = entry.get(f"{key}_ci95")
    runs = entry.get("runs") if isinstance(entry.get("runs"), int) else None
    corrected = entry.get(f"{key}_corrected")
    if _finite(corrected) and isinstance(ci, list) and len(ci) == 2 and all(_finite(c) for c in ci):
        return Interval(float(corrected), float(ci[0]), float(ci[1]), runs, "bootstrap over runs")
    value = float(entry[key]) if _finite(entry.get(key)) else NAN
    return Interval(value, NAN, NAN, runs, "bootstrap over runs")


def _d4(v: float) -> str:
    return _digits(v, 4)


def _d5(v: float) -> str:
    return _digits(v, 5)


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
        (who, key): _fig5_interval(entry, key)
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
            f"mean |Delta D| {_bounds(ivs['dnc', 'mean_abs_delta_d'], _d4)} vs CMPC "
            f"{_bounds(ivs['cmpc', 'mean_abs_delta_d'], _d4)}, mean |Delta VC| "
            f"{_bounds(ivs['dnc', 'mean_abs_delta_vc'], _d5)} vs CMPC "
            f"{_bounds(ivs['cmpc', 'mean_abs_delta_vc'], _d5)} (bias-corrected, basic "
            "bootstrap over runs)"
        )
    else:
        interval = "not recorded (this fig5.json predates bias-corrected intervals: rerun Fig. 5)"
    which = "bias-corrected " if known else ""
    n = ivs["dnc", "mean_abs_delta_d"].n or runs
    return Claim(
        f"Fig. 5: {label} on quadrotors stays closer to its point-mass flock than CMPC",
        ok,
        f"{which}mean |Delta D| {_d4(ivs['dnc', 'mean_abs_delta_d'].value)} vs CMPC "
        f"{_d4(ivs['cmpc', 'mean_abs_delta_d'].value)}, mean |Delta VC| "
        f"{_d5(ivs['dnc', 'mean_abs_delta_vc'].value)} vs CMPC "
        f"{_d5(ivs['cmpc', 'mean_abs_delta_vc'].value)}",
        interval,
        n,
        "runs per controller and plant, paired",
        settled,
    )


def _claim_item(c: Claim) -> str:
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
        f'{_e(c.text)}: <span class="evidence">{_e(c.detail)}</span>. 95% interval: '
        f'<span class="interval">{_e(c.interval)}</span>. <span class="n">{_e(n)}</span>.'
        f"{note}</li>"
    )


# --- the header --------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelInfo:
    """A learned model the report evaluated, and where it came from."""

    label: str
    folder: Path | None
    meta: dict[str, Any] | None
    shipped_as: str | None
    evaluations: tuple[str, ...]
    meta_error: str = ""
    """Why ``meta`` is None: ``not found`` or ``unreadable (...)``."""
    in_root: bool = False
    """Whether the model folder lies inside the report's folder (trained by this
    reproduce run, e.g. ``ROOT/models/NAME/model``)."""


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _norm_label(key: str) -> str:
    return key if key.startswith("dnc-") else f"dnc-{key}"


def _model_folder(
    label: str,
    root: Path,
    folders: list[Path],
    given: Mapping[str, str | Path],
    recorded: Sequence[str] = (),
) -> Path | None:
    """The model folder of DNC ``label``: given, else from the evaluations' configs or
    ``recorded`` model strings (Fig. 5's ``fig5.json``), else ``root/models/NAME``."""
    if label in given:
        return Path(given[label])
    strings = [_read_toml(folder / label / "config.toml").get("model") for folder in folders]
    candidates: list[Path] = []
    for model in [*strings, *recorded]:
        if isinstance(model, str) and model:
            p = Path(model)
            candidates += [p] if p.is_absolute() else [p, root / p]
            candidates.append(resolve_model(model))  # a shipped model's bare name
    name = label.removeprefix("dnc-")
    candidates += [root / "models" / name / "model", root / "models" / name]
    for c in candidates:
        if (c / "model.json").is_file():
            return c
    return candidates[0] if candidates else None


def _read_model_json(folder: Path | None) -> tuple[dict[str, Any] | None, str]:
    """``(model.json as a dict, '')`` or ``(None, why)``: not found, or unreadable with
    the parser's reason (a damaged file is not a missing one)."""
    if folder is None:
        return None, "not found"
    path = folder / "model.json"
    if not path.is_file():
        return None, "not found"
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return None, f"unreadable ({type(exc).__name__}: {exc})"
    if not isinstance(doc, dict):
        return None, f"unreadable (a JSON {type(doc).__name__}, not an object)"
    return doc, ""


def _inside(folder: Path | None, root: Path) -> bool:
    if folder is None:
        return False
    try:
        folder.resolve().relative_to(root.resolve())
    except (ValueError, OSError):
        return False
    return True


def _shipped_name(folder: Path | None) -> str | None:
    """The shipped name of a folder inside the package's shipped models, else None."""
    if folder is None:
        return None
    try:
        folder.resolve().relative_to(shipped_root().resolve())
    except (ValueError, OSError):
        return None
    return folder.resolve().name


def model_infos(
    root: Path,
    folders: Mapping[str, Path],
    labels: Mapping[str, list[str]],
    models: Mapping[str, str | Path],
    shipped: Mapping[str, str],
    recorded: Mapping[str, list[str]] | None = None,
) -> list[ModelInfo]:
    """Every DNC of ``labels`` (evaluation key -> controller labels) with its model.json.

    Shipped, in this order of precedence: named in ``shipped``, ``provenance.shipped_as``
    in model.json, or a folder inside the package's shipped models. ``recorded``: DNC
    label -> model strings an evaluation without per-controller configs recorded
    (Fig. 5).
    """
    given = {_norm_label(k): v for k, v in models.items()}
    ship = {_norm_label(k): v for k, v in shipped.items()}
    where: dict[str, list[str]] = {}
    for key, ls in labels.items():
        for label in ls:
            # An ensemble (dnc-A+B+C) is no model of its own: its members are listed;
            # a filtered row (NAME@cbf) flies the model of its unfiltered one.
            if label.startswith("dnc") and ENSEMBLE_SEP not in label and SAFETY_SEP not in label:
                where.setdefault(label, []).append(key)
    out = []
    for label, keys in where.items():
        evals = [folders[k] for k in keys if k in folders]
        folder = _model_folder(label, root, evals, given, (recorded or {}).get(label, []))
        meta, error = _read_model_json(folder)
        prov = (meta or {}).get("provenance")
        prov = prov if isinstance(prov, dict) else {}
        name = ship.get(label) or prov.get("shipped_as") or _shipped_name(folder)
        out.append(
            ModelInfo(
                label,
                folder,
                meta,
                str(name) if name else None,
                tuple(keys),
                error,
                _inside(folder, root),
            )
        )
    return out


def _provenance_html(info: ModelInfo) -> str:
    """What model.json says about where a model came from, field by field."""
    if info.meta is None:
        where = f" at {info.folder}" if info.folder is not None else ""
        why = info.meta_error or "not found"
        return f"<em>model.json {_e(why)}{_e(where)}: provenance unknown</em>"
    prov = info.meta.get("provenance")
    items: list[tuple[str, str]] = []
    if isinstance(prov, dict):
        seeds = prov.get("training_seeds")
        wall = prov.get("training_wall_seconds")
        items = [
            ("command", f"<code>{_e(prov['command'])}</code>" if prov.get("command") else ""),
            ("data seed", _e(prov.get("data_seed", ""))),
            (
                "training seeds",
                _e(", ".join(map(str, seeds)) if isinstance(seeds, list) else seeds or ""),
            ),
            ("dataset fingerprint", _e(_fingerprint_text(prov))),
            ("git commit", _e(prov.get("git_commit", ""))),
            ("training wall time", f"{wall / 60:.1f} min" if _finite(wall) else ""),
        ]
        items = [(k, v) for k, v in items if v != ""]
        if not items:
            items = [("provenance", "recorded but empty")]
    else:
        data = info.meta.get("data") if isinstance(info.meta.get("data"), dict) else {}
        train = info.meta.get("training")
        train = train if isinstance(train, dict) else {}
        dagger = info.meta.get("dagger")
        items = [
            ("provenance", "not recorded (model trained by older code); model.json says"),
            ("data.path", _e(data.get("path", "-"))),
            ("training.seed", _e(train.get("seed", "-"))),
            ("training.epochs", _e(train.get("epochs", "-"))),
            ("DAgger rounds", _e(len(dagger) if isinstance(dagger, list) else 0)),
        ]
    return "<br>".join(f"{_e(k)}: {v}" for k, v in items)


def _fingerprint_text(prov: Mapping[str, Any]) -> str:
    """The dataset fingerprint of a provenance, or why there is none ('' if the
    provenance has no such field)."""
    fp, why = prov.get("dataset_fingerprint"), prov.get("dataset_fingerprint_error")
    if fp:
        return str(fp)
    if why:
        return f"none (the dataset could not be fingerprinted: {why})"
    return "none recorded" if "dataset_fingerprint" in prov else ""


def _origin(info: ModelInfo) -> str:
    """Where a model came from, as far as its folder and model.json show it."""
    if info.shipped_as:
        return f"shipped with the package as {_e(info.shipped_as)}"
    if info.meta is None:
        # No readable model.json: neither shipped nor trained here can be told.
        return "origin unknown"
    if info.in_root:
        return "trained in this run"
    where = f" ({info.folder})" if info.folder is not None else ""
    return f"neither shipped nor trained in this run: a model from elsewhere{_e(where)}"


def _models_table(infos: list[ModelInfo]) -> str:
    if not infos:
        return "<p>No learned controller (DNC) was evaluated: only the baselines.</p>"
    body = "".join(
        f"<tr><td>{_e(i.label)}</td><td>{_e(', '.join(i.evaluations))}</td>"
        f"<td>{_origin(i)}</td><td class='prov'>{_provenance_html(i)}</td></tr>"
        for i in infos
    )
    return (
        '<table class="models"><tr><th>Model</th><th>evaluated in</th><th>origin</th>'
        f"<th>provenance</th></tr>{body}</table>"
    )


def _run_span(first: Any, runs: Any) -> str:
    if isinstance(first, int) and isinstance(runs, int) and runs > 0:
        return f"{first}-{first + runs - 1}" if runs > 1 else str(first)
    return "-"


def _one(values: list[Any]) -> str:
    """The one value of a list, or all of them when they differ ('-' when none)."""
    distinct = list(dict.fromkeys(v for v in values if v is not None))
    return ", ".join(map(str, distinct)) if distinct else "-"


def _evaluations_table(
    folders: Mapping[str, Path], loaded: Mapping[str, dict[str, Any]], fig5: Path | None
) -> str:
    """Per evaluation: scenario, size, controllers, runs and the seed they came from."""
    body = []
    for key, ev in loaded.items():
        rows = ev["rows"]
        configs = [_read_toml(folders[key] / label / "config.toml") for label in rows]
        firsts = [c.get("first_run") for c in configs if c]
        first = firsts[0] if firsts and all(f == firsts[0] for f in firsts) else None
        runs = [r.get("runs") for r in rows.values()]
        body.append(
            f"<tr><td>{_e(key)}</td><td>{_e(_one([r.get('scenario') for r in rows.values()]))}"
            f"</td><td>{_e(_one([r.get('agents') for r in rows.values()]))}</td>"
            f"<td>{_e(', '.join(rows))}</td><td>{_e(_one(runs))}</td>"
            f"<td>{_e(_one([r.get('seed') for r in rows.values()]))}</td>"
            f"<td>{_e(_run_span(first, runs[0]) if len(set(runs)) == 1 else '-')}</td>"
            f"<td>{_e(_one([r.get('control_steps') for r in rows.values()]))}</td></tr>"
        )
    if fig5 is not None:
        cfg = _fig5_config(fig5)
        table = (_read_json(fig5 / "fig5.json") or {}).get("table") or {}
        runs = cfg.get("runs")
        if runs is None:
            runs = _one([t.get("runs") for t in table.values()])
        scen = cfg.get("scenario") if isinstance(cfg.get("scenario"), dict) else {}
        body.append(
            f"<tr><td>fig5</td><td>{_e(scen.get('name', '-'))} (point masses and "
            f"quadrotors)</td><td>{_e(scen.get('agents', '-'))}</td>"
            f"<td>{_e(', '.join(table))}</td><td>{_e(runs)} per plant</td>"
            f"<td>{_e(cfg.get('seed', '-'))}</td>"
            f"<td>{_e(_run_span(cfg.get('first_run', 0), cfg.get('runs')))}</td>"
            f"<td>-</td></tr>"
        )
    if not body:
        return ""
    return (
        '<table class="evals"><tr><th>Evaluation</th><th>scenario</th><th>agents</th>'
        "<th>controllers</th><th>runs per controller</th><th>seed</th><th>run indices</th>"
        "<th>control steps per run</th></tr>" + "".join(body) + "</table>"
        "<p>Every controller of an evaluation flies the same initial states: run i of "
        "seed s is drawn from <code>default_rng([s, i])</code>. Training data use another "
        "seed (see each model's provenance), so no evaluation state was seen in training.</p>"
    )


def _fig5_models(folder: Path | None, table: Mapping[str, Any]) -> dict[str, list[str]]:
    """DNC label -> the model strings a Fig. 5 folder records: ``model`` in each
    fig5.json row, else reproduce's ``stage.json`` controllers (``dnc:PATH``)."""
    if folder is None:
        return {}
    out: dict[str, list[str]] = {}
    for label, entry in table.items():
        model = entry.get("model") if isinstance(entry, Mapping) else None
        if isinstance(model, str) and model:
            out.setdefault(label, []).append(model)
    spec = (_read_json(folder / "stage.json") or {}).get("spec")
    specs = spec.get("controllers") if isinstance(spec, dict) else None
    for c in specs if isinstance(specs, list) else []:
        if (
            isinstance(c, str)
            and c.startswith("dnc:")
            and ENSEMBLE_SEP not in c
            and SAFETY_SEP not in c
        ):
            model = Path(c[len("dnc:") :])
            # The label rule of evaluate.ControllerSpec: reproduce keeps NAME/model.
            name = model.parent.name if model.name == "model" else model.name
            out.setdefault(f"dnc-{name}", []).append(str(model))
    return out


def _fig5_config(folder: Path) -> dict[str, Any]:
    """The run config of a Fig. 5 folder, from reproduce's ``stage.json`` ({} if none):
    fig5.json itself does not record runs and seed."""
    spec = (_read_json(folder / "stage.json") or {}).get("spec")
    cfg = spec.get("config") if isinstance(spec, dict) else None
    return cfg if isinstance(cfg, dict) else {}


def _legend(cl: list[Claim]) -> str:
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


def _header(
    profile: str,
    description: str,
    infos: list[ModelInfo],
    folders: Mapping[str, Path],
    loaded: Mapping[str, dict[str, Any]],
    fig5: Path | None,
    cl: list[Claim],
) -> str:
    intro = (
        f"<p>Profile <strong>{_e(profile)}</strong>. {_e(description)} "
        f"neuroflock {_e(__version__)}. Every number below is recomputed from this run's "
        "stored trajectories; the paper's numbers are from its Tables I-III.</p>"
    )
    return (
        f'<header id="report-header"><h1>neuroflock report: {_e(profile)} profile</h1>'
        + intro
        + _block("Models evaluated", _models_table(infos))
        + _block("Evaluation runs and seeds", _evaluations_table(folders, loaded, fig5))
        + _block("Reading PASS and FAIL", _legend(cl))
        + "</header>"
    )


# --- tables ------------------------------------------------------------------------------


def _paper_cell(p: tuple[float, ...] | None, i: int, sd: int | None = None) -> str:
    if not p:
        return "<td>-</td>"
    text = _num(p[i]) + (f" &plusmn; {_num(p[sd])}" if sd is not None else "")
    return f"<td>{text}</td>"


def _flocking_table(key: str, ev: dict[str, Any], title: str) -> str:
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
                cells = f"<td>{_with_bounds(d, _pct)}</td><td>{_with_bounds(v, _pct)}</td>"
        body.append(
            f"<tr><td>{_e(label)}</td><td>{_num(r.get('runs'))}</td>"
            f"<td>{_num(r['final_diameter_mean'])}</td>"
            f"<td>{_num(r.get('final_diameter_sd'))}</td>"
            f"<td>{_bounds(mean_interval(r, 'final_diameter'))}</td>"
            f"<td>{_num(r['final_vc_mean'])}</td><td>{_num(r.get('final_vc_sd'))}</td>"
            f"<td>{_bounds(mean_interval(r, 'final_vc'))}</td>{cells}"
            f"<td>{_num(r.get('ic_count'))}</td>{_components_cell(r)}"
            f"<td>{_num(r.get('step_ms'))}</td>{_paper_cell(p, 0, 1)}{_paper_cell(p, 2)}"
            f"<td>{ratio}</td></tr>"
        )
    return _block(title, f"<table>{head}{''.join(body)}</table>")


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


def _seed_table(title: str, ev: dict[str, Any]) -> str:
    """Mean and SD over training seeds of each seeded DNC's row ('' if none)."""
    groups = seed_groups(ev["rows"])
    if not groups:
        return ""
    head = "<tr><th>Model</th><th>seeds</th>" + "".join(
        f"<th>{_e(name)}: mean</th><th>SD</th>" for _, name in SEED_METRICS
    )
    body = []
    for label, rows in groups.items():
        cells = []
        for key, _ in SEED_METRICS:
            v = np.array([float(r[key]) for r in rows])
            cells.append(f"<td>{_num(v.mean(), rate=key == 'ic_rate')}</td>")
            cells.append(f"<td>{_num(v.std(ddof=1), rate=key == 'ic_rate')}</td>")
        body.append(f"<tr><td>{_e(label)}</td><td>{len(rows)}</td>{''.join(cells)}</tr>")
    return f"<h3>{_e(title)}: across training seeds</h3><table>{head}</tr>{''.join(body)}</table>"


SAFETY = {
    "ic": ("IC (agent-agent)", "min_distance"),
    "oc": ("OC (agent-obstacle)", "min_obstacle_distance"),
    "pc": ("PC (agent-predator)", "min_predator_distance"),
}
"""Collision kind -> (column group title, row key of its minimum distance)."""


def _safety_table(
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
        f"<th colspan='4'>{_e(SAFETY[kind][0])}: {_e(key)}</th>" for key, _, kind in groups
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
                _num(r.get(f"{kind}_count")),
                _with_bounds(rate_interval(r, kind), _rate),
                _num(states(r)),
                _num(r.get(SAFETY[kind][1])),
            ]
        ptxt = ""
        if with_paper:
            p = paper.COLLISIONS.get(paper_name(label))
            ptxt = (
                "<td>" + (" / ".join(f"{p[c][1]:.2f}%" for c in ("ic", "oc", "pc")) if p else "-")
            ) + "</td>"
        body.append(
            f"<tr><td>{_e(label)}</td>" + "".join(f"<td>{c}</td>" for c in cells) + ptxt + "</tr>"
        )
    table = (
        f"<table><tr><th rowspan='2'>Model</th>{top}{paper_head}</tr><tr>{sub}</tr>"
        + "".join(body)
        + "</table>"
    )
    return _block(title, table)


def _fig5_section(folder: Path, table: dict[str, dict[str, Any]]) -> str:
    rows = []
    for k, v in table.items():
        d, vc = _fig5_interval(v, "mean_abs_delta_d"), _fig5_interval(v, "mean_abs_delta_vc")
        # The corrected estimate beside its interval (none for an older fig5.json).
        cd = _d4(d.value) if d.known else "-"
        cvc = _d5(vc.value) if vc.known else "-"
        rows.append(
            f"<tr><td>{_e(k)}</td><td>{_num(v.get('runs'))}</td>"
            f"<td>{_d4(v['mean_abs_delta_d'])}</td><td>{cd}</td><td>{_bounds(d, _d4)}</td>"
            f"<td>{_d5(v['mean_abs_delta_vc'])}</td><td>{cvc}</td><td>{_bounds(vc, _d5)}</td>"
            f"<td>{_digits(v['final_diameter_point'], 3)}</td>"
            f"<td>{_digits(v['final_diameter_quad'], 3)}</td><td>{v['ic_count_point']}</td>"
            f"<td>{v['ic_count_quad']}</td></tr>"
        )
    return _block(
        "Fig. 5: 3D point masses vs quadrotors (signed Delta D(t), Delta VC(t))",
        _img(folder / "fig5.png", "Fig. 5")
        + "<table><tr><th>Controller</th><th>runs per plant</th><th>mean |Delta D| of the "
        "curves</th><th>bias-corrected</th><th>95% CI</th><th>mean |Delta VC| of the "
        "curves</th><th>bias-corrected</th><th>95% CI</th><th>D point</th>"
        "<th>D quad</th><th>IC point</th><th>IC quad</th></tr>" + "".join(rows) + "</table>"
        "<p>The mean over time of |Delta(t)| of the plotted curves is biased upward: where "
        "the true difference is near zero, the noise of a mean over the runs alone makes "
        "it positive. The bias-corrected value subtracts the bias the bootstrap over runs "
        "measures; its 95% interval is the basic bootstrap interval, and the claim above "
        "compares the corrected values.</p>",
    )


ROBUST_COLUMNS = (
    ("final_diameter_mean", "Diameter", False),
    ("final_vc_mean", "VC", False),
    ("ic_rate", "IC rate", True),
    ("oc_rate", "OC rate", True),
    ("pc_rate", "PC rate", True),
    ("components_final_mean", "Components", False),
    ("min_distance", "Min distance", False),
)


def _robustness_blocks(folder: Path) -> str:
    """A table and the curves of each ``robustness_KIND.json`` in ``folder`` (the
    perturbation sweeps; docs/robustness.md says what each level means)."""
    parts = [
        "<p>Metrics against one perturbation's level, the others off, on the same "
        "initial states (seed 0); the metrics read the true state. noise: the SD of "
        "sensed neighbours' positions (length) and velocities (length / time); delay: "
        "control steps; dropout: probability a sensed neighbour is lost per control "
        "step; wind: fraction of amax (docs/robustness.md).</p>"
    ]
    for path in sorted(folder.glob("robustness_*.json")):
        doc = _read_json(path)
        rows = doc.get("rows") if doc else None
        if not isinstance(rows, list) or not rows:
            parts.append(f"<p>{_e(path.name)}: unreadable, not shown.</p>")
            continue
        kind = str(doc.get("kind", path.stem.removeprefix("robustness_")))
        cols = [c for c in ROBUST_COLUMNS if any(c[0] in r for r in rows)]
        head = "".join(f"<th>{t}</th>" for _, t, _ in cols)
        body = "".join(
            f"<tr><td>{r.get('level', 0):g}</td><td>{_e(str(r.get('controller')))}</td>"
            + "".join(f"<td>{_num(r[k], rate=rate) if k in r else '-'}</td>" for k, _, rate in cols)
            + "</tr>"
            for r in rows
        )
        table = f"<table><tr><th>{_e(kind)}</th><th>Model</th>{head}</tr>{body}</table>"
        png = folder / f"robustness_{kind}.png"
        figure = _img(png, f"metrics against {kind}") if png.exists() else ""
        parts.append(_block(f"Robustness to {_e(kind)}", table + figure))
    return "".join(parts)


def _img(path: Path, alt: str) -> str:
    if not path.exists():
        return f"<p><em>missing: {_e(path.name)}</em></p>"
    mime = {"png": "image/png", "gif": "image/gif", "svg": "image/svg+xml"}[path.suffix[1:]]
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{_e(alt)}" src="data:{mime};base64,{data}">'


def _animation(folder: Path, labels: list[str]) -> tuple[str, Path] | None:
    """The one animation shown for an evaluation: its first DNC's run 0, else the first
    controller that has one (a GIF per controller would make the page tens of MB)."""
    gifs = [(label, folder / label / "animation.gif") for label in labels]
    gifs = [(label, g) for label, g in gifs if g.exists()]
    dncs = [(label, g) for label, g in gifs if label.startswith("dnc")]
    pool = dncs or gifs
    return pool[0] if pool else None


CSS = """body{font-family:sans-serif;max-width:1280px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:90%}td,th{border:1px solid #bbb;
padding:3px 6px;text-align:right}th{background:#eee}td:first-child{text-align:left}
img{max-width:100%}header{border-bottom:2px solid #888;margin-bottom:1em}
td.prov{text-align:left;font-size:90%}.models td{text-align:left}
.pass{color:#060;font-weight:bold}.fail{color:#b00;font-weight:bold}
.frag{color:#b00;font-weight:bold;font-size:85%}.unsettled{color:#a60}
li.claim{margin:.4em 0}.evidence{color:#333}
.anims figure{display:inline-block;margin:4px}.anims img{width:300px}"""


def write_report(
    root: str | Path,
    evals: Mapping[str, Path],
    *,
    profile: str,
    description: str = "",
    notes: list[str] | None = None,
    timing_rows: list[dict[str, Any]] | None = None,
    sizes_rows: list[dict[str, Any]] | None = None,
    models: Mapping[str, str | Path] | None = None,
    shipped: Mapping[str, str] | None = None,
    chain: Path | None = None,
    sizes_plot: Path | None = None,
    robustness: Path | None = None,
) -> Path:
    """Write ``root/index.html`` from the evaluation folders ``evals`` (key -> folder).

    Args:
      root: where ``index.html`` goes (and, by default, where ``models/NAME/model``
        folders are looked for).
      evals: keys ``basic``, ``collision``, ``obstacles``, ``predator``,
        ``collision_n35``, ``obstacles_m10``, ``basic3d`` (any subset) -> folders of
        :func:`~neuroflock.workflows.evaluate.evaluate`; ``fig5`` -> a folder of
        :func:`~neuroflock.workflows.compare_plants.compare_plants`.
      profile: the profile's name, shown in the header.
      description: what the profile runs, from the profile itself
        (:func:`~neuroflock.workflows.reproduce.profile_summary`), shown after its name.
      notes: lines of the Notes section.
      timing_rows: ``{"label", "step_ms"}`` rows of the timing table.
      sizes_rows: rows of the flock-size sweep.
      models: DNC label (``dnc-NAME``) or model name (``NAME``) -> its model folder,
        for the header's provenance. Models not given are found from each evaluation's
        ``LABEL/config.toml`` (its ``model``), then ``root/models/NAME/model``.
      shipped: DNC label or model name -> the name it ships under, for models that
        came with the package; every other model is shown as trained in this run
        unless its ``model.json`` provenance has ``shipped_as`` or its folder lies in
        the package's shipped models.
      chain: evaluation folder of the chain check (a small model trained end to end in
        this run, :func:`~neuroflock.workflows.reproduce.reproduce`'s quick profile):
        its own section and header rows, never a claim.
      sizes_plot: the size sweep's ms-per-step figure (``sizes_ms.png``), shown beside
        its table.
      robustness: folder of the robustness sweeps
        (:func:`~neuroflock.workflows.robustness.perturb_sweep`): a table and a figure
        per ``robustness_KIND.json`` found there.
    """
    root = Path(root)
    folders = dict(evals)
    fig5 = folders.pop("fig5", None)
    loaded = {k: load_evaluation(p) for k, p in folders.items()}
    fig5_doc = (_read_json(fig5 / "fig5.json") or {}) if fig5 else {}
    fig5_table: dict[str, dict[str, Any]] = fig5_doc.get("table") or {}

    dmpc_cfgs = {
        key: _read_toml(folders[key] / label / "config.toml").get("dmpc") or {}
        for key, ev in loaded.items()
        for label in ev["rows"]
        if paper_name(label) == "DMPC"
    }
    cl = claims(loaded, {k: our_dmpc(c) for k, c in dmpc_cfgs.items()})
    c5 = fig5_claim(fig5_table, _fig5_config(fig5).get("runs") if fig5 else None)
    cl += [c5] if c5 is not None else []

    labels = {k: list(ev["rows"]) for k, ev in loaded.items()}
    if fig5_table:
        labels["fig5"] = list(fig5_table)
    # The chain check shows in the header (its model, its runs) but makes no claim.
    head_folders, head_loaded = dict(folders), dict(loaded)
    if chain is not None:
        head_folders["chain"] = chain
        head_loaded["chain"] = load_evaluation(chain)
        labels["chain"] = list(head_loaded["chain"]["rows"])
    infos = model_infos(
        root, head_folders, labels, models or {}, shipped or {}, _fig5_models(fig5, fig5_table)
    )
    parts = [_header(profile, description, infos, head_folders, head_loaded, fig5, cl)]

    claim_list = "".join(_claim_item(c) for c in cl)
    parts.append(
        _section(
            "claims",
            "The paper's claims",
            (f"<ul>{claim_list}</ul>" + _which_dmpc(loaded, dmpc_cfgs))
            if cl
            else "<p>None of these evaluations covers one of the paper's claims.</p>",
        )
    )
    tables = _tables(loaded, timing_rows, sizes_rows)
    if sizes_plot is not None and sizes_plot.exists():
        tables += _block(
            "Flock size: ms per control step against agents (log-log)",
            _img(sizes_plot, "ms per control step against flock size"),
        )
    parts.append(_section("tables", "Tables", tables))
    if robustness is not None:
        parts.append(_section("robustness", "Robustness", _robustness_blocks(robustness)))
    if chain is not None:
        chain_info = next((i for i in infos if "chain" in i.evaluations), None)
        parts.append(
            _section(
                "chain",
                "Chain check: a model trained in this run",
                chain_summary(head_loaded["chain"], chain_info)
                + _flocking_table("chain", head_loaded["chain"], "Chain check, basic flocking"),
            )
        )

    figures = _fig5_section(fig5, fig5_table) if fig5 is not None else ""
    for key, folder in folders.items():
        figures += _block(
            f"Fig. 3 ({key}): diameter and VC over time",
            _img(folder / "fig3_curves.png", f"Fig. 3 {key}"),
        )
    parts.append(_section("figures", "Figures", figures))
    # A few runs of every controller, chain check included (empty without trajectories).
    player = player_html(player_data(head_folders, labels))
    parts.append(_section("player", "Trajectory player", player))

    anims = ""
    for key, folder in folders.items():
        found = _animation(folder, labels[key])
        if found is not None:
            label, gif = found
            anims += _block(
                f"{key}: {label}, run 0",
                f"<div class='anims'><figure>{_img(gif, f'{key} {label}')}"
                f"<figcaption>{_e(label)}, evaluation run 0</figcaption></figure></div>",
            )
    parts.append(_section("animations", "Animations (one per evaluation)", anims))
    if notes:
        parts.append(
            _section(
                "notes", "Notes", "<ul>" + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>"
            )
        )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>neuroflock report "
        f"({_e(profile)})</title><style>{CSS}{PLAYER_CSS}</style></head><body>{''.join(parts)}</body></html>"
    )
    write_text(root / "index.html", page)
    return root / "index.html"


def _loss_fell(meta: Mapping[str, Any] | None) -> tuple[bool | None, str]:
    """Whether a model's training loss fell, from its model.json: the first fit's
    validation loss (first epoch vs best) and DAgger's on-policy MSE (first round vs
    last). ``(None, why)`` when model.json records neither."""
    if not meta:
        return None, "model.json unreadable or not found"
    said, fell = [], []
    hist = meta.get("history")
    # history rows: [epoch, train loss, validation loss, seconds]
    vals = (
        [h[2] for h in hist if isinstance(h, list) and len(h) > 2 and _finite(h[2])]
        if (isinstance(hist, list))
        else []
    )
    if len(vals) >= 2:
        fell.append(min(vals) < vals[0])
        said.append(f"first fit: validation loss {vals[0]:.4g} -> best {min(vals):.4g}")
    rounds = meta.get("dagger")
    mses = (
        [r.get("on_policy_mse") for r in rounds if isinstance(r, dict)]
        if (isinstance(rounds, list))
        else []
    )
    mses = [m for m in mses if _finite(m)]
    if len(mses) >= 2:
        fell.append(mses[-1] < mses[0])
        said.append(
            f"DAgger: on-policy MSE {mses[0]:.4g} in round 1 -> {mses[-1]:.4g} in round {len(mses)}"
        )
    if not fell:
        return None, "model.json records no loss history"
    return all(fell), "; ".join(said)


def chain_summary(ev: Mapping[str, Any], info: ModelInfo | None) -> str:
    """What the chain check shows, each part checked: the chain ran and gave a model
    (its model.json readable), its losses fell, and whether it flocks (every run ended
    in one connected group without a colliding state). The flight figures below are
    no quality claim: the claims above are judged on the other models."""
    rows = ev.get("rows") or {}
    label, row = next(iter(rows.items()), ("-", {}))
    loaded = info is not None and info.meta is not None
    fell, how = _loss_fell(info.meta if info is not None else None)
    comps, ic = row.get("components_final_mean"), row.get("ic_count")
    flocks = _finite(comps) and not fragmented(row) and ic == 0
    runs = row.get("runs")
    items = [
        (
            "The chain ran end to end on this machine: CMPC data, a fit and DAgger rounds "
            f"gave {label}, "
            + (
                "whose model.json was read back and which flew the evaluation runs."
                if loaded
                else f"but its model.json is {info.meta_error if info else 'not found'}."
            ),
            loaded,
        ),
        (
            (
                "Its training loss fell"
                if fell
                else ("Its training loss did not fall" if fell is False else "Loss history")
            )
            + f": {how}.",
            fell,
        ),
        (
            f"{'It flocks' if flocks else 'It does not flock'} on {_num(runs)} runs of the "
            f"evaluation seed: {_num(comps)} connected groups at the end on average, "
            f"{_num(ic)} colliding states, final diameter "
            f"{_num(row.get('final_diameter_mean'))}"
            + (
                "."
                if flocks
                else " (the chain runs; this small model is no evidence of "
                "what the trained models above do)."
            ),
            flocks,
        ),
    ]
    lis = "".join(
        f'<li class="chain-check"><span class="{"pass" if ok else "fail"}">'
        f"{'YES' if ok else ('NO' if ok is False else 'UNKNOWN')}</span> {_e(text)}</li>"
        for text, ok in items
    )
    return (
        "<p>A small basic DNN trained end to end here on the profile's small budgets. "
        "This check shows that the chain runs, nothing more: its flight figures are "
        "<strong>not a quality claim</strong>, and it is not one of the models the "
        "paper's claims above are judged on.</p>"
        f"<ul>{lis}</ul>"
    )


def _which_dmpc(
    loaded: Mapping[str, dict[str, Any]], configs: Mapping[str, Mapping[str, Any]]
) -> str:
    """Our DMPC of the collision evaluation beside the paper's DMPC figures ('' without
    one): the claims against DMPC name which one they compare with."""
    ev = loaded.get("collision")
    label = next((k for k in (ev or {}).get("rows", {}) if paper_name(k) == "DMPC"), None)
    p = paper.FLOCKING.get("collision", {}).get("DMPC")
    if ev is None or label is None or not p:
        return ""
    r = ev["rows"][label]
    cfg = configs.get("collision", {})
    hood = our_dmpc(cfg) or "not recorded"
    omega = cfg.get("omega")
    ic = paper.COLLISIONS.get("DMPC", {}).get("ic")
    rows = (
        f"<tr><td>ours ({_e(label)}, this run)</td><td>{_e(hood)}</td>"
        f"<td>{_e(_num(omega) if _finite(omega) else '-')}</td>"
        f"<td>{_num(r['final_diameter_mean'])}</td><td>{_num(r.get('final_diameter_sd'))}</td>"
        f"<td>{_num(r['final_vc_mean'])}</td><td>{_num(r.get('final_vc_sd'))}</td>"
        f"<td>{_num(r.get('ic_count'))}</td>{_components_cell(r)}</tr>"
        "<tr><td>the paper's (Tables II, III)</td><td>not stated</td><td>30</td>"
        f"<td>{_num(p[0])}</td><td>{_num(p[1])}</td><td>{_num(p[2])}</td><td>{_num(p[3])}</td>"
        f"<td>{_num(ic[0]) if ic else '-'}</td><td>fragmented (the paper's text)</td></tr>"
    )
    return _block(
        "Which DMPC: ours beside the paper's (collision avoidance, 30 agents)",
        "<p>The claims against DMPC say which DMPC they compare with. Ours senses its "
        "neighbourhood as below and holds the flock together without collisions; "
        f"{PAPER_DMPC_NOTE}, so a DNC that loses to our DMPC has not lost to the "
        "paper's. The lines 'beats the paper's DMPC figures' compare our DNCs with the "
        "paper's printed numbers (other initial states: only our side has an interval)."
        "</p><table><tr><th>DMPC</th><th>neighbourhood</th><th>separation weight "
        "omega</th><th>diameter</th><th>SD</th><th>VC</th><th>SD</th><th>IC states</th>"
        f"<th>components</th></tr>{rows}</table>",
    )


def _paper_ms(label: str) -> str:
    p = paper.STEP_MS.get(paper_name(label))
    return "-" if p is None else f"{p:g}"


def _tables(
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
            parts.append(_flocking_table(key, loaded[key], title))
            parts.append(_seed_table(title, loaded[key]))
    table_iii = [
        (key, loaded[key], kind)
        for key, kind in (("collision", "ic"), ("obstacles", "oc"), ("predator", "pc"))
        if key in loaded
    ]
    parts.append(_safety_table("Table III: collisions", table_iii, with_paper=True))
    if "collision_n35" in loaded:
        ev = loaded["collision_n35"]
        parts.append(
            _safety_table("Generalisation: collisions, 35 agents", [("collision_n35", ev, "ic")])
        )
    if "obstacles_m10" in loaded:
        ev = loaded["obstacles_m10"]
        parts.append(
            _safety_table(
                "Generalisation: collisions, 10 obstacles",
                [("obstacles_m10", ev, "ic"), ("obstacles_m10", ev, "oc")],
            )
        )
    if timing_rows:
        rows = "".join(
            f"<tr><td>{_e(t['label'])}</td><td>{t['step_ms']:.3f}</td>"
            f"<td>{_paper_ms(t['label'])}</td></tr>"
            for t in timing_rows
        )
        parts.append(
            _block(
                "Time per control step (one flock, ms)",
                f"<table><tr><th>Model</th><th>ours</th><th>paper</th></tr>{rows}</table>",
            )
        )
    if sizes_rows:
        rows = []
        for r in sizes_rows:
            head = f"<tr><td>{r['agents']}</td><td>{_e(r['controller'])}</td>"
            if "skipped" in r:
                rows.append(f"{head}<td colspan='7'>skipped: {_e(r['skipped'])}</td></tr>")
                continue
            rows.append(
                f"{head}<td>{r['runs']}</td><td>{_num(r['final_diameter_mean'])}</td>"
                f"<td>{_num(r['final_vc_mean'])}</td><td>{_num(r['ic_rate'], rate=True)}</td>"
                f"{_components_cell(r)}<td>{r['step_ms']:.3f}</td></tr>"
            )
        parts.append(
            _block(
                "Flock size (basic flocking): metrics and ms per control step",
                "<table><tr><th>Agents</th><th>Model</th><th>Runs</th><th>Diameter</th>"
                "<th>VC</th><th>IC rate</th><th>Components</th><th>ms / step</th></tr>"
                + "".join(rows)
                + "</table>",
            )
        )
    return "".join(parts)
