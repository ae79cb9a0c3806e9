"""The report's header: the profile, the models evaluated with their provenance, the
evaluation runs and seeds, and how to read PASS and FAIL.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from neuroflock.controllers.dnc import ENSEMBLE_SEP
from neuroflock.controllers.safety import SAFETY_SEP
from neuroflock.core.version import __version__
from neuroflock.workflows.report.cells import esc, html_block
from neuroflock.workflows.report.claims import Claim, legend
from neuroflock.workflows.report.provenance import ModelInfo, models_table, read_json, read_toml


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
        configs = [read_toml(folders[key] / label / "config.toml") for label in rows]
        firsts = [c.get("first_run") for c in configs if c]
        first = firsts[0] if firsts and all(f == firsts[0] for f in firsts) else None
        runs = [r.get("runs") for r in rows.values()]
        body.append(
            f"<tr><td>{esc(key)}</td><td>{esc(_one([r.get('scenario') for r in rows.values()]))}"
            f"</td><td>{esc(_one([r.get('agents') for r in rows.values()]))}</td>"
            f"<td>{esc(', '.join(rows))}</td><td>{esc(_one(runs))}</td>"
            f"<td>{esc(_one([r.get('seed') for r in rows.values()]))}</td>"
            f"<td>{esc(_run_span(first, runs[0]) if len(set(runs)) == 1 else '-')}</td>"
            f"<td>{esc(_one([r.get('control_steps') for r in rows.values()]))}</td></tr>"
        )
    if fig5 is not None:
        cfg = fig5_config(fig5)
        table = (read_json(fig5 / "fig5.json") or {}).get("table") or {}
        runs = cfg.get("runs")
        if runs is None:
            runs = _one([t.get("runs") for t in table.values()])
        scen = cfg.get("scenario") if isinstance(cfg.get("scenario"), dict) else {}
        body.append(
            f"<tr><td>fig5</td><td>{esc(scen.get('name', '-'))} (point masses and "
            f"quadrotors)</td><td>{esc(scen.get('agents', '-'))}</td>"
            f"<td>{esc(', '.join(table))}</td><td>{esc(runs)} per plant</td>"
            f"<td>{esc(cfg.get('seed', '-'))}</td>"
            f"<td>{esc(_run_span(cfg.get('first_run', 0), cfg.get('runs')))}</td>"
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


def fig5_models(folder: Path | None, table: Mapping[str, Any]) -> dict[str, list[str]]:
    """DNC label -> the model strings a Fig. 5 folder records: ``model`` in each
    fig5.json row, else reproduce's ``stage.json`` controllers (``dnc:PATH``)."""
    if folder is None:
        return {}
    out: dict[str, list[str]] = {}
    for label, entry in table.items():
        model = entry.get("model") if isinstance(entry, Mapping) else None
        if isinstance(model, str) and model:
            out.setdefault(label, []).append(model)
    spec = (read_json(folder / "stage.json") or {}).get("spec")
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


def fig5_config(folder: Path) -> dict[str, Any]:
    """The run config of a Fig. 5 folder, from reproduce's ``stage.json`` ({} if none):
    fig5.json itself does not record runs and seed."""
    spec = (read_json(folder / "stage.json") or {}).get("spec")
    cfg = spec.get("config") if isinstance(spec, dict) else None
    return cfg if isinstance(cfg, dict) else {}


def header(
    profile: str,
    description: str,
    infos: list[ModelInfo],
    folders: Mapping[str, Path],
    loaded: Mapping[str, dict[str, Any]],
    fig5: Path | None,
    cl: list[Claim],
) -> str:
    intro = (
        f"<p>Profile <strong>{esc(profile)}</strong>. {esc(description)} "
        f"neuroflock {esc(__version__)}. Every number below is recomputed from this run's "
        "stored trajectories; the paper's numbers are from its Tables I-III.</p>"
    )
    return (
        f'<header id="report-header"><h1>neuroflock report: {esc(profile)} profile</h1>'
        + intro
        + html_block("Models evaluated", models_table(infos))
        + html_block("Evaluation runs and seeds", _evaluations_table(folders, loaded, fig5))
        + html_block("Reading PASS and FAIL", legend(cl))
        + "</header>"
    )
