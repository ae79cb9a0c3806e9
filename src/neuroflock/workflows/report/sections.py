"""The report's other sections: Fig. 5, the robustness sweeps, the animations, the chain
check and which DMPC the claims compare with.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from neuroflock.workflows import paper
from neuroflock.workflows.report.cells import (
    bounds,
    components_cell,
    d4,
    d5,
    esc,
    fixed,
    fragmented,
    html_block,
    img,
    num,
)
from neuroflock.workflows.report.claims import PAPER_DMPC_NOTE, our_dmpc, paper_name
from neuroflock.workflows.report.intervals import fig5_interval, finite
from neuroflock.workflows.report.provenance import ModelInfo, read_json


def fig5_section(folder: Path, table: dict[str, dict[str, Any]]) -> str:
    rows = []
    for k, v in table.items():
        d, vc = fig5_interval(v, "mean_abs_delta_d"), fig5_interval(v, "mean_abs_delta_vc")
        # The corrected estimate beside its interval (none for an older fig5.json).
        cd = d4(d.value) if d.known else "-"
        cvc = d5(vc.value) if vc.known else "-"
        rows.append(
            f"<tr><td>{esc(k)}</td><td>{num(v.get('runs'))}</td>"
            f"<td>{d4(v['mean_abs_delta_d'])}</td><td>{cd}</td><td>{bounds(d, d4)}</td>"
            f"<td>{d5(v['mean_abs_delta_vc'])}</td><td>{cvc}</td><td>{bounds(vc, d5)}</td>"
            f"<td>{fixed(v['final_diameter_point'], 3)}</td>"
            f"<td>{fixed(v['final_diameter_quad'], 3)}</td><td>{v['ic_count_point']}</td>"
            f"<td>{v['ic_count_quad']}</td></tr>"
        )
    return html_block(
        "Fig. 5: 3D point masses vs quadrotors (signed Delta D(t), Delta VC(t))",
        img(folder / "fig5.png", "Fig. 5")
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


def robustness_blocks(folder: Path) -> str:
    """A table and the curves of each ``robustness_KIND.json`` in ``folder`` (the
    perturbation sweeps; docs/robustness.md says what each level means)."""
    parts = [
        "<p>Metrics against one perturbation's level, the others off, on the same "
        "initial states (seed 0); the metrics read the true state. noise: the SD of "
        "sensed neighbours' positions (length) and velocities (length / time); delay: "
        "control steps; dropout: probability a sensed neighbour is lost per control "
        "step; wind: fraction of amax; delay+predict: the delay with each agent's "
        "constant-velocity prediction, wind+observer: the wind with its disturbance "
        "observer (docs/robustness.md).</p>"
    ]
    for path in sorted(folder.glob("robustness_*.json")):
        doc = read_json(path)
        rows = doc.get("rows") if doc else None
        if not isinstance(rows, list) or not rows:
            parts.append(f"<p>{esc(path.name)}: unreadable, not shown.</p>")
            continue
        kind = str(doc.get("kind", path.stem.removeprefix("robustness_")))
        cols = [c for c in ROBUST_COLUMNS if any(c[0] in r for r in rows)]
        head = "".join(f"<th>{t}</th>" for _, t, _ in cols)
        body = "".join(
            f"<tr><td>{r.get('level', 0):g}</td><td>{esc(str(r.get('controller')))}</td>"
            + "".join(f"<td>{num(r[k], rate=rate) if k in r else '-'}</td>" for k, _, rate in cols)
            + "</tr>"
            for r in rows
        )
        table = f"<table><tr><th>{esc(kind)}</th><th>Model</th>{head}</tr>{body}</table>"
        png = folder / f"robustness_{kind}.png"
        figure = img(png, f"metrics against {kind}") if png.exists() else ""
        parts.append(html_block(f"Robustness to {esc(kind)}", table + figure))
    return "".join(parts)


def animation(folder: Path, labels: list[str]) -> tuple[str, Path] | None:
    """The one animation shown for an evaluation: its first DNC's run 0, else the first
    controller that has one (a GIF per controller would make the page tens of MB)."""
    gifs = [(label, folder / label / "animation.gif") for label in labels]
    gifs = [(label, g) for label, g in gifs if g.exists()]
    dncs = [(label, g) for label, g in gifs if label.startswith("dnc")]
    pool = dncs or gifs
    return pool[0] if pool else None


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
        [h[2] for h in hist if isinstance(h, list) and len(h) > 2 and finite(h[2])]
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
    mses = [m for m in mses if finite(m)]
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
    flocks = finite(comps) and not fragmented(row) and ic == 0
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
            f"{'It flocks' if flocks else 'It does not flock'} on {num(runs)} runs of the "
            f"evaluation seed: {num(comps)} connected groups at the end on average, "
            f"{num(ic)} colliding states, final diameter "
            f"{num(row.get('final_diameter_mean'))}"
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
        f"{'YES' if ok else ('NO' if ok is False else 'UNKNOWN')}</span> {esc(text)}</li>"
        for text, ok in items
    )
    return (
        "<p>A small basic DNN trained end to end here on the profile's small budgets. "
        "This check shows that the chain runs, nothing more: its flight figures are "
        "<strong>not a quality claim</strong>, and it is not one of the models the "
        "paper's claims above are judged on.</p>"
        f"<ul>{lis}</ul>"
    )


def which_dmpc(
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
        f"<tr><td>ours ({esc(label)}, this run)</td><td>{esc(hood)}</td>"
        f"<td>{esc(num(omega) if finite(omega) else '-')}</td>"
        f"<td>{num(r['final_diameter_mean'])}</td><td>{num(r.get('final_diameter_sd'))}</td>"
        f"<td>{num(r['final_vc_mean'])}</td><td>{num(r.get('final_vc_sd'))}</td>"
        f"<td>{num(r.get('ic_count'))}</td>{components_cell(r)}</tr>"
        "<tr><td>the paper's (Tables II, III)</td><td>not stated</td><td>30</td>"
        f"<td>{num(p[0])}</td><td>{num(p[1])}</td><td>{num(p[2])}</td><td>{num(p[3])}</td>"
        f"<td>{num(ic[0]) if ic else '-'}</td><td>fragmented (the paper's text)</td></tr>"
    )
    return html_block(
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
