""":func:`write_report`: the self-contained ``index.html`` assembled from its sections."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuroflock.core.io import write_text
from neuroflock.workflows.player import PLAYER_CSS, player_data, player_html
from neuroflock.workflows.report.cells import esc, html_block, html_section, img
from neuroflock.workflows.report.claims import (
    Claim,
    claim_item,
    claim_pairs,
    claims,
    fig5_claim,
    load_evaluation,
    our_dmpc,
    pairs_table,
    paper_name,
)
from neuroflock.workflows.report.header import fig5_config, fig5_models, header
from neuroflock.workflows.report.provenance import model_infos, read_json, read_toml
from neuroflock.workflows.report.sections import (
    animation,
    chain_summary,
    fig5_section,
    robustness_blocks,
    which_dmpc,
)
from neuroflock.workflows.report.tables import all_tables, flocking_table

CSS = """body{font-family:sans-serif;max-width:1280px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:90%}td,th{border:1px solid #bbb;
padding:3px 6px;text-align:right}th{background:#eee}td:first-child{text-align:left}
img{max-width:100%}header{border-bottom:2px solid #888;margin-bottom:1em}
td.prov{text-align:left;font-size:90%}.models td{text-align:left}
.pass{color:#060;font-weight:bold}.fail{color:#b00;font-weight:bold}
.frag{color:#b00;font-weight:bold;font-size:85%}.unsettled{color:#a60}
li.claim{margin:.4em 0}.evidence{color:#333}
.anims figure{display:inline-block;margin:4px}.anims img{width:300px}"""


@dataclass(frozen=True)
class ReportExtras:
    """What :func:`write_report` shows beside the evaluations (every field optional).

    Attributes:
      description: what the profile runs, from the profile itself
        (:func:`~neuroflock.workflows.reproduce.profiles.profile_summary`), shown after
        its name.
      notes: lines of the Notes section.
      timing_rows: ``{"label", "step_ms"}`` rows of the timing table.
      sizes_rows: rows of the flock-size sweep.
      sizes_plot: the size sweep's ms-per-step figure (``sizes_ms.png``), shown beside
        its table.
      models: DNC label (``dnc-NAME``) or model name (``NAME``) -> its model folder,
        for the header's provenance. Models not given are found from each evaluation's
        ``LABEL/config.toml`` (its ``model``), then ``root/models/NAME/model``.
      shipped: DNC label or model name -> the name it ships under, for models that
        came with the package; every other model is shown as trained in this run
        unless its ``model.json`` provenance has ``shipped_as`` or its folder lies in
        the package's shipped models.
      chain: evaluation folder of the chain check (a small model trained end to end in
        this run, :func:`~neuroflock.workflows.reproduce.orchestrate.reproduce`'s quick
        profile): its own section and header rows, never a claim.
      robustness: folder of the robustness sweeps
        (:func:`~neuroflock.workflows.robustness.perturb_sweep`): a table and a figure
        per ``robustness_KIND.json`` found there.
    """

    description: str = ""
    notes: list[str] | None = None
    timing_rows: list[dict[str, Any]] | None = None
    sizes_rows: list[dict[str, Any]] | None = None
    sizes_plot: Path | None = None
    models: Mapping[str, str | Path] | None = None
    shipped: Mapping[str, str] | None = None
    chain: Path | None = None
    robustness: Path | None = None


def write_report(
    root: str | Path,
    evals: Mapping[str, Path],
    *,
    profile: str,
    extras: ReportExtras = ReportExtras(),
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
      extras: the header's description and provenance, notes, timings, size sweep,
        chain check and robustness sweeps (:class:`ReportExtras`).
    """
    root = Path(root)
    x = extras
    folders = dict(evals)
    fig5 = folders.pop("fig5", None)
    loaded = {k: load_evaluation(p) for k, p in folders.items()}
    fig5_doc = (read_json(fig5 / "fig5.json") or {}) if fig5 else {}
    fig5_table: dict[str, dict[str, Any]] = fig5_doc.get("table") or {}
    dmpc_cfgs = _dmpc_configs(folders, loaded)
    dmpc_words = {k: our_dmpc(c) for k, c in dmpc_cfgs.items()}
    cl = claims(loaded, dmpc_words)
    c5 = fig5_claim(fig5_table, fig5_config(fig5).get("runs") if fig5 else None)
    cl += [c5] if c5 is not None else []
    pairs = claim_pairs(loaded, dmpc_words, (c5,) if c5 is not None else ())

    labels = {k: list(ev["rows"]) for k, ev in loaded.items()}
    if fig5_table:
        labels["fig5"] = list(fig5_table)
    # The chain check shows in the header (its model, its runs) but makes no claim.
    head_folders, head_loaded = dict(folders), dict(loaded)
    if x.chain is not None:
        head_folders["chain"] = x.chain
        head_loaded["chain"] = load_evaluation(x.chain)
        labels["chain"] = list(head_loaded["chain"]["rows"])
    infos = model_infos(
        root, head_folders, labels, x.models or {}, x.shipped or {}, fig5_models(fig5, fig5_table)
    )
    parts = [header(profile, x.description, infos, head_folders, head_loaded, fig5, cl)]
    parts.append(_claims_section(cl, loaded, dmpc_cfgs, pairs_table(pairs)))
    parts.append(_tables_section(loaded, x.timing_rows, x.sizes_rows, x.sizes_plot))
    if x.robustness is not None:
        parts.append(html_section("robustness", "Robustness", robustness_blocks(x.robustness)))
    if x.chain is not None:
        parts.append(_chain_section(head_loaded["chain"], infos))
    parts.append(_figures_section(folders, fig5, fig5_table))
    # A few runs of every controller, chain check included (empty without trajectories).
    player = player_html(player_data(head_folders, labels))
    parts.append(html_section("player", "Trajectory player", player))
    parts.append(_animations_section(folders, labels))
    if x.notes:
        items = "".join(f"<li>{esc(n)}</li>" for n in x.notes)
        parts.append(html_section("notes", "Notes", f"<ul>{items}</ul>"))
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>neuroflock report "
        f"({esc(profile)})</title><style>{CSS}{PLAYER_CSS}</style></head><body>{''.join(parts)}</body></html>"
    )
    write_text(root / "index.html", page)
    return root / "index.html"


def _chain_section(chain: dict[str, Any], infos: list[Any]) -> str:
    """The chain check's section: its summary and flocking table."""
    chain_info = next((i for i in infos if "chain" in i.evaluations), None)
    return html_section(
        "chain",
        "Chain check: a model trained in this run",
        chain_summary(chain, chain_info)
        + flocking_table("chain", chain, "Chain check, basic flocking"),
    )


def _dmpc_configs(
    folders: Mapping[str, Path], loaded: Mapping[str, dict[str, Any]]
) -> dict[str, dict[str, Any]]:
    """Evaluation key -> the ``[dmpc]`` table of its DMPC's ``config.toml`` ({} if none)."""
    return {
        key: read_toml(folders[key] / label / "config.toml").get("dmpc") or {}
        for key, ev in loaded.items()
        for label in ev["rows"]
        if paper_name(label) == "DMPC"
    }


def _claims_section(
    cl: list[Claim],
    loaded: Mapping[str, dict[str, Any]],
    dmpc_cfgs: Mapping[str, Mapping[str, Any]],
    pairs: str = "",
) -> str:
    """The claims, one PASS/FAIL line each, and which DMPC they compare with; then
    each claim judged twice, side by side (``pairs``: :func:`pairs_table`)."""
    claim_list = "".join(claim_item(c) for c in cl)
    twice = (
        html_block(
            "Each claim twice: the paper-style models and the recommended model",
            "<p>The lines above judge the paper's DNN and LSTM (the reproduction); here "
            "each claim is also judged for the scenario's recommended model (<code>neuroflock "
            "models</code>, what --controller dnc flies without --model), where it flew.</p>"
            + pairs,
        )
        if pairs
        else ""
    )
    return html_section(
        "claims",
        "The paper's claims",
        (f"<ul>{claim_list}</ul>" + which_dmpc(loaded, dmpc_cfgs) + twice)
        if cl
        else "<p>None of these evaluations covers one of the paper's claims.</p>",
    )


def _tables_section(
    loaded: Mapping[str, dict[str, Any]],
    timing_rows: list[dict[str, Any]] | None,
    sizes_rows: list[dict[str, Any]] | None,
    sizes_plot: Path | None,
) -> str:
    """The Tables section, with the size sweep's figure after its table."""
    tables = all_tables(loaded, timing_rows, sizes_rows)
    if sizes_plot is not None and sizes_plot.exists():
        tables += html_block(
            "Flock size: ms per control step against agents (log-log)",
            img(sizes_plot, "ms per control step against flock size"),
        )
    return html_section("tables", "Tables", tables)


def _figures_section(
    folders: Mapping[str, Path], fig5: Path | None, fig5_table: dict[str, dict[str, Any]]
) -> str:
    """Fig. 5 and each evaluation's Fig. 3 curves."""
    figures = fig5_section(fig5, fig5_table) if fig5 is not None else ""
    for key, folder in folders.items():
        figures += html_block(
            f"Fig. 3 ({key}): diameter and VC over time",
            img(folder / "fig3_curves.png", f"Fig. 3 {key}"),
        )
    return html_section("figures", "Figures", figures)


def _animations_section(folders: Mapping[str, Path], labels: Mapping[str, list[str]]) -> str:
    """One animation per evaluation (see :func:`animation`)."""
    anims = ""
    for key, folder in folders.items():
        found = animation(folder, labels[key])
        if found is not None:
            label, gif = found
            anims += html_block(
                f"{key}: {label}, run 0",
                f"<div class='anims'><figure>{img(gif, f'{key} {label}')}"
                f"<figcaption>{esc(label)}, evaluation run 0</figcaption></figure></div>",
            )
    return html_section("animations", "Animations (one per evaluation)", anims)
