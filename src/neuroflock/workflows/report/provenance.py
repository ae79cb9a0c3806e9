"""Which learned models the report evaluated and where each came from: shipped with the
package, trained in this run, or from elsewhere, as its folder and ``model.json`` show.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuroflock.controllers.dnc import ENSEMBLE_SEP
from neuroflock.controllers.safety import SAFETY_SEP
from neuroflock.learning.modelio import resolve_model, shipped_root
from neuroflock.workflows.report.cells import esc
from neuroflock.workflows.report.intervals import finite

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


def read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}


def read_json(path: Path) -> dict[str, Any] | None:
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
    strings = [read_toml(folder / label / "config.toml").get("model") for folder in folders]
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
        return f"<em>model.json {esc(why)}{esc(where)}: provenance unknown</em>"
    prov = info.meta.get("provenance")
    items: list[tuple[str, str]] = []
    if isinstance(prov, dict):
        seeds = prov.get("training_seeds")
        wall = prov.get("training_wall_seconds")
        items = [
            ("command", f"<code>{esc(prov['command'])}</code>" if prov.get("command") else ""),
            ("data seed", esc(prov.get("data_seed", ""))),
            (
                "training seeds",
                esc(", ".join(map(str, seeds)) if isinstance(seeds, list) else seeds or ""),
            ),
            ("dataset fingerprint", esc(_fingerprint_text(prov))),
            ("git commit", esc(prov.get("git_commit", ""))),
            ("training wall time", f"{wall / 60:.1f} min" if finite(wall) else ""),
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
            ("data.path", esc(data.get("path", "-"))),
            ("training.seed", esc(train.get("seed", "-"))),
            ("training.epochs", esc(train.get("epochs", "-"))),
            ("DAgger rounds", esc(len(dagger) if isinstance(dagger, list) else 0)),
        ]
    return "<br>".join(f"{esc(k)}: {v}" for k, v in items)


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
        return f"shipped with the package as {esc(info.shipped_as)}"
    if info.meta is None:
        # No readable model.json: neither shipped nor trained here can be told.
        return "origin unknown"
    if info.in_root:
        return "trained in this run"
    where = f" ({info.folder})" if info.folder is not None else ""
    return f"neither shipped nor trained in this run: a model from elsewhere{esc(where)}"


def models_table(infos: list[ModelInfo]) -> str:
    if not infos:
        return "<p>No learned controller (DNC) was evaluated: only the baselines.</p>"
    body = "".join(
        f"<tr><td>{esc(i.label)}</td><td>{esc(', '.join(i.evaluations))}</td>"
        f"<td>{_origin(i)}</td><td class='prov'>{_provenance_html(i)}</td></tr>"
        for i in infos
    )
    return (
        '<table class="models"><tr><th>Model</th><th>evaluated in</th><th>origin</th>'
        f"<th>provenance</th></tr>{body}</table>"
    )
