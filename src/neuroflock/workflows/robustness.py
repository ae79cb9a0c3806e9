"""Robustness curves: metrics against one perturbation's level (issue #29).

``neuroflock evaluate SCEN --sweep KIND=L1,L2,...`` flies every controller on the same
seeded initial states at every level of one perturbation of ``[perturb]``
(:data:`SWEEPS`: ``noise`` sets the position SD to L and the velocity SD to L as
well, in length / time; ``delay`` in control steps; ``dropout`` a probability;
``wind`` and ``actuation`` fractions of amax; ``delay+predict`` and ``wind+observer``
the same levels with their compensation on, :data:`COMPENSATION`), the other
perturbations as the config has them. Each (level, controller) row is written to
``rows/`` when it finishes (atomically, with its config, named by the hash of the
run's identity), so a killed sweep resumes where it stopped, a row whose config
changed is recomputed, and sweeps of several kinds into one folder share their
level-0 rows. Each sweep writes
``robustness_KIND.json``, ``robustness_KIND.md`` and ``robustness_KIND.png`` (one
panel per metric, one line per controller).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.api import check_config, simulate
from neuroflock.controllers.dnc import member_models
from neuroflock.core.config import RunConfig, run_identity, validate
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import write_json, write_text
from neuroflock.core.version import run_stamp
from neuroflock.learning.modelio import read_meta, resolve_model
from neuroflock.scenarios import scenario_of
from neuroflock.workflows.evaluate import ControllerSpec, check_seeds

SWEEPS: dict[str, tuple[str, ...]] = {
    "noise": ("pos_noise", "vel_noise"),
    "delay": ("delay",),
    "dropout": ("dropout",),
    "wind": ("wind",),
    "actuation": ("actuation",),
    "delay+predict": ("delay",),
    "wind+observer": ("wind",),
}
"""Sweep kinds and the ``[perturb]`` fields each sets to the level."""
COMPENSATION: dict[str, dict[str, Any]] = {
    "delay+predict": {"predict": "constant_velocity"},
    "wind+observer": {"observer": 0.5},
}
"""The compensated kinds: the ``[perturb]`` fields each also sets, whatever the level
(docs/robustness.md: constant-velocity prediction; the disturbance observer at gain 0.5)."""
ROBUST_KEYS = (
    "final_diameter_mean",
    "final_diameter_sd",
    "final_vc_mean",
    "ic_rate",
    "oc_rate",
    "pc_rate",
    "components_final_mean",
    "min_distance",
)
"""The metrics each row keeps (those the scenario has)."""
PANELS = (
    ("final_diameter_mean", "final diameter"),
    ("final_vc_mean", "velocity convergence"),
    ("ic_rate", "IC rate"),
    ("hazard_rate", "OC / PC rate"),
    ("components_final_mean", "components"),
)


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``KIND=L1,L2,...`` -> (kind, levels); ConfigError with one line if malformed."""
    kind, sep, rest = text.partition("=")
    kind = kind.strip()
    if not sep or kind not in SWEEPS:
        raise ConfigError(
            f"--sweep takes KIND=L1,L2,... with KIND one of {', '.join(SWEEPS)}, got {text!r}"
        )
    try:
        levels = [float(x) for x in rest.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--sweep levels must be numbers, got {rest!r}") from None
    if not levels:
        raise ConfigError(f"--sweep {kind} needs at least one level")
    if SWEEPS[kind] == ("delay",) and any(x != int(x) for x in levels):
        raise ConfigError(f"--sweep delay levels are whole control steps, got {rest!r}")
    return kind, levels


def perturbed(cfg: RunConfig, kind: str, level: float) -> RunConfig:
    """``cfg`` with the ``[perturb]`` fields of sweep ``kind`` at ``level`` (validated)."""
    value: float | int = int(level) if SWEEPS[kind] == ("delay",) else float(level)
    changes: dict[str, Any] = dict.fromkeys(SWEEPS[kind], value)
    changes.update(COMPENSATION.get(kind, {}))
    c = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, **changes))
    return validate(c)


def _row_key(c: RunConfig) -> str:
    """The row's name: its run identity and, for a DNC, its models' weight digests (the
    config names a model, and a shipped name or folder can be given new weights)."""
    ident: dict[str, Any] = run_identity(c)
    if c.controller == "dnc":
        ident["model_weights"] = [
            read_meta(resolve_model(m)).get("weights_sha256") for m in member_models(c.model)
        ]
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def perturb_sweep(
    cfg: RunConfig,
    specs: Sequence[ControllerSpec],
    kind: str,
    levels: Sequence[float],
    out: str | Path,
    *,
    progress: Callable[..., Callable[[int], None] | None] | None = None,
) -> list[dict[str, Any]]:
    """Every controller at every level of sweep ``kind``; writes the tables and curves.

    Args:
      cfg: scenario, runs, time, seed, and any other perturbations held fixed.
      specs: the controllers (``NAME@cbf`` for the filtered variants).
      kind: a key of :data:`SWEEPS`; levels: its values (validated like the config).
      out: output folder; ``rows/`` keeps each finished row for resuming.
      progress: ``progress(label)`` returns a per-step callback for one run.
    Returns:
      One row per (level, controller): ``level``, ``controller``, ``runs`` and the
      metrics of :data:`ROBUST_KEYS` that the scenario has.
    """
    if kind not in SWEEPS:
        raise ConfigError(f"unknown sweep {kind!r} (known: {', '.join(SWEEPS)})")
    configs = [
        (lv, s, check_config(s.config(perturbed(cfg, kind, lv)))) for lv in levels for s in specs
    ]
    check_seeds(cfg, list(specs))
    out = Path(out)
    rows = []
    for level, spec, c in configs:
        key = _row_key(c)
        path = out / "rows" / f"{key}.json"
        row = _load_row(path, key)
        if row is None:
            step = progress(f"{kind} {level:g}, {spec.label}") if progress else None
            summary = simulate(c, progress=step).summary()
            row = {"controller": spec.label, "runs": c.runs, "key": key}
            row.update({k: summary[k] for k in _keys(c) if k in summary})
            write_json(path, {"row": row, "config": dataclasses.asdict(c)})
        rows.append({"level": level, **row})
    meta = {"kind": kind, "fields": list(SWEEPS[kind]), "config": dataclasses.asdict(cfg)}
    meta["stamp"] = run_stamp()  # the results pages print where the sweep ran
    write_json(out / f"robustness_{kind}.json", {**meta, "rows": rows})
    write_text(out / f"robustness_{kind}.md", robustness_markdown(rows, kind))
    robustness_figure(rows, kind, out / f"robustness_{kind}.png")
    return rows


def _keys(c: RunConfig) -> tuple[str, ...]:
    """:data:`ROBUST_KEYS` less the hazard rates a scenario cannot have."""
    scen = scenario_of(c)
    drop = set()
    if not (scen.has_obstacles and c.scenario.obstacles):
        drop.add("oc_rate")
    if not scen.has_predator:
        drop.add("pc_rate")
    return tuple(k for k in ROBUST_KEYS if k not in drop)


def _load_row(path: Path, key: str) -> dict[str, Any] | None:
    """A finished row of the same config, or None (missing, unreadable or changed:
    recomputed; an unreadable one is said so, not skipped in silence)."""
    if not path.exists():
        return None
    try:
        row = json.loads(path.read_text())["row"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"{path}: unreadable ({err}); running that row again")
        return None
    return row if row.get("key") == key and "controller" in row else None


def _fmt(value: Any, pct: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100 * value:.2f}%" if pct else f"{value:.4g}"


def robustness_markdown(rows: Sequence[dict[str, Any]], kind: str) -> str:
    """The sweep as a Markdown table, one line per (level, controller)."""
    buf = io.StringIO()
    head = "controller | runs | D | SD | VC | IC | OC | PC | components | min dist"
    buf.write(f"| {kind} | {head} |\n")
    buf.write("|---|---|---|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        buf.write(
            f"| {r['level']:g} | {r['controller']} | {r['runs']} | "
            f"{_fmt(r.get('final_diameter_mean'))} | {_fmt(r.get('final_diameter_sd'))} | "
            f"{_fmt(r.get('final_vc_mean'))} | {_fmt(r.get('ic_rate'), True)} | "
            f"{_fmt(r.get('oc_rate'), True)} | {_fmt(r.get('pc_rate'), True)} | "
            f"{_fmt(r.get('components_final_mean'))} | {_fmt(r.get('min_distance'))} |\n"
        )
    return buf.getvalue()


def robustness_figure(rows: Sequence[dict[str, Any]], kind: str, path: str | Path) -> Path:
    """One panel per metric of :data:`PANELS` against the level, a line per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def has(key: str) -> bool:
        keys = ("oc_rate", "pc_rate") if key == "hazard_rate" else (key,)
        return any(r.get(k) is not None for r in rows for k in keys)

    panels = [p for p in PANELS if has(p[0])]  # no OC / PC panel without a hazard
    fig, axes = plt.subplots(1, len(panels), figsize=(3.0 * len(panels), 3.0), dpi=70)
    axes = np.atleast_1d(axes)
    labels = list(dict.fromkeys(r["controller"] for r in rows))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for label in labels:
            pts = []
            for r in rows:
                if r["controller"] != label:
                    continue
                value = r.get(key)
                if key == "hazard_rate":
                    value = r.get("oc_rate", r.get("pc_rate"))
                if value is not None:
                    pts.append((r["level"], value))
            if pts:
                x, y = zip(*sorted(pts), strict=True)
                ax.plot(x, y, marker="o", label=label)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(kind, fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
