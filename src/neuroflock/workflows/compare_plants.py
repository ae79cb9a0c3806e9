"""Paper Sec. V / Fig. 5: does a controller fly quadrotors as well as point masses?

Every controller flies the same initial states twice, once on the 3D point mass it
was designed (or trained) on and once on quadrotors with the cascaded PID; the
signed differences of the run-averaged curves

.. math::
   \\Delta D(t) = \\overline{D}_{point}(t) - \\overline{D}_{quad}(t), \\qquad
   \\Delta VC(t) = \\overline{VC}_{point}(t) - \\overline{VC}_{quad}(t)

are plotted (Fig. 5), and their mean absolute values tabulated. The paper claims the
DNC's differences stay closer to zero than CMPC's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.api import Result, check_config, simulate
from neuroflock.core.config import RunConfig
from neuroflock.core.io import atomic_path, write_json, write_text
from neuroflock.workflows.evaluate import ControllerSpec, check_seeds


@dataclass(frozen=True)
class PlantComparison:
    """Per controller label: the signed curves and their mean absolute values."""

    time: np.ndarray
    delta_d: dict[str, np.ndarray]
    delta_vc: dict[str, np.ndarray]
    table: dict[str, dict[str, float]]


def deltas(point: Result, quad: Result) -> tuple[np.ndarray, np.ndarray]:
    """Signed ``(Delta D(t), Delta VC(t))`` over control steps, averaged over runs."""
    cp, cq = point.metrics.curves, quad.metrics.curves
    return cp["diameter_mean"] - cq["diameter_mean"], cp["vc_mean"] - cq["vc_mean"]


def compare_plants(
    cfg: RunConfig,
    specs: list[ControllerSpec],
    out: str | Path,
    *,
    progress: Callable[[str], Callable[[int], None] | None] | None = None,
) -> PlantComparison:
    """Fly every controller on point masses and on quadrotors from the same states.

    ``cfg`` must be a 3D scenario (e.g. ``basic3d``); its plant kind is overridden.
    Writes ``fig5.png``/``fig5.svg``, ``fig5.json`` and ``fig5.md`` into ``out``.
    """
    out = Path(out)
    check_seeds(cfg, specs)
    time = None
    delta_d: dict[str, np.ndarray] = {}
    delta_vc: dict[str, np.ndarray] = {}
    table: dict[str, dict[str, float]] = {}
    for spec in specs:
        results = {}
        for kind in ("point", "quadrotor"):
            c = dataclasses.replace(
                cfg,
                controller=spec.name,
                model=spec.model,
                plant=dataclasses.replace(cfg.plant, kind=kind),
            )
            label = f"{spec.label}-{kind}"
            results[kind] = simulate(
                check_config(c), progress=progress(label) if progress else None
            )
        dd, dvc = deltas(results["point"], results["quadrotor"])
        time = results["point"].metrics.curves["time"]
        delta_d[spec.label], delta_vc[spec.label] = dd, dvc
        table[spec.label] = {
            "mean_abs_delta_d": float(np.nanmean(np.abs(dd))),
            "mean_abs_delta_vc": float(np.nanmean(np.abs(dvc))),
            "final_diameter_point": results["point"].metrics.final_diameter_mean,
            "final_diameter_quad": results["quadrotor"].metrics.final_diameter_mean,
            "ic_count_point": results["point"].metrics.ic_count,
            "ic_count_quad": results["quadrotor"].metrics.ic_count,
        }
    assert time is not None
    comp = PlantComparison(time, delta_d, delta_vc, table)
    _figure(comp, out / "fig5")
    write_json(
        out / "fig5.json",
        {
            "table": table,
            "time": time.tolist(),
            "delta_d": {k: v.tolist() for k, v in delta_d.items()},
            "delta_vc": {k: v.tolist() for k, v in delta_vc.items()},
        },
    )
    write_text(out / "fig5.md", markdown(table))
    return comp


def markdown(table: dict[str, dict[str, Any]]) -> str:
    rows = [
        "| Controller | mean abs Delta D | mean abs Delta VC | D point | D quad |",
        "|---|---|---|---|---|",
    ]
    for label, t in table.items():
        rows.append(
            f"| {label} | {t['mean_abs_delta_d']:.4f} | {t['mean_abs_delta_vc']:.5f} | "
            f"{t['final_diameter_point']:.3f} | {t['final_diameter_quad']:.3f} |"
        )
    return "\n".join(rows) + "\n"


def _figure(comp: PlantComparison, stem: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4))
    FigureCanvasAgg(fig)
    ax_d, ax_v = fig.subplots(1, 2)
    for label in comp.delta_d:
        ax_d.plot(comp.time, comp.delta_d[label], label=label)
        ax_v.plot(comp.time, comp.delta_vc[label], label=label)
    for ax, name in ((ax_d, "Delta D(t) = D point - D quad"), (ax_v, "Delta VC(t)")):
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(xlabel="time", title=name)
        ax.grid(alpha=0.3)
    ax_d.legend()
    fig.tight_layout()
    for suffix in (".png", ".svg"):
        with atomic_path(stem.with_suffix(suffix)) as tmp:
            fig.savefig(tmp, format=suffix[1:], dpi=110)
