"""Paper Sec. V / Fig. 5: does a controller fly quadrotors as well as point masses?

Every controller flies the same initial states twice, once on the 3D point mass it
was designed (or trained) on and once on quadrotors with the cascaded PID; the
signed differences of the run-averaged curves

.. math::
   \\Delta D(t) = \\overline{D}_{point}(t) - \\overline{D}_{quad}(t), \\qquad
   \\Delta VC(t) = \\overline{VC}_{point}(t) - \\overline{VC}_{quad}(t)

are plotted (Fig. 5), and their mean absolute values tabulated with the number of
runs and a 95% bootstrap interval over runs. The paper claims the DNC's differences
stay closer to zero than CMPC's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from neuroflock.api import Result, check_config, simulate
from neuroflock.core.config import RunConfig
from neuroflock.core.io import atomic_path, write_json, write_text
from neuroflock.workflows.evaluate import ControllerSpec, check_seeds
from neuroflock.workflows.stats import BOOTSTRAP_SAMPLES

if TYPE_CHECKING:
    from matplotlib.figure import Figure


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


def mean_abs_interval(
    per_run: np.ndarray, *, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> list[float]:
    """95% percentile bootstrap interval ``[lo, hi]`` of ``mean_t |mean_runs delta(t)|``.

    ``per_run``: signed per-run differences ``(runs, steps)`` (NaN at steps the metrics
    skipped). Runs are resampled as wholes because run i on point masses and run i on
    quadrotors start from the same state; the statistic is not a mean of per-run
    values (the absolute value is taken after averaging over runs), so no t interval
    applies.
    """
    x = np.asarray(per_run, dtype=np.float64)
    # Steps the metrics skipped are NaN in every run: drop them (no empty-slice means).
    x = x[:, np.isfinite(x).all(axis=0)]
    if x.size == 0:
        return [float("nan"), float("nan")]
    rng = np.random.default_rng(seed)
    stats = np.empty(samples)
    # Chunks keep the resampled (chunk, runs, steps) array small for long runs.
    chunk = 100
    for start in range(0, samples, chunk):
        idx = rng.integers(0, x.shape[0], size=(min(chunk, samples - start), x.shape[0]))
        means = np.nanmean(x[idx], axis=1)
        stats[start : start + len(idx)] = np.nanmean(np.abs(means), axis=1)
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return [float(lo), float(hi)]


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
        cp, cq = results["point"].metrics.curves, results["quadrotor"].metrics.curves
        table[spec.label] = {
            "mean_abs_delta_d": float(np.nanmean(np.abs(dd))),
            "mean_abs_delta_vc": float(np.nanmean(np.abs(dvc))),
            # Added keys (older fig5.json files lack them): the runs behind each mean
            # and 95% intervals over them, so the report can say how sure each is.
            "runs": int(cp["diameter"].shape[0]),
            "mean_abs_delta_d_ci95": mean_abs_interval(cp["diameter"] - cq["diameter"]),
            "mean_abs_delta_vc_ci95": mean_abs_interval(cp["vc"] - cq["vc"]),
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
    fig = fig5_plot(comp)
    for suffix in (".png", ".svg"):
        with atomic_path(stem.with_suffix(suffix)) as tmp:
            fig.savefig(tmp, format=suffix[1:], dpi=110)


def fig5_plot(comp: PlantComparison) -> Figure:
    """Fig. 5: the signed Delta D(t) and Delta VC(t) of every controller, axes labelled."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4))
    FigureCanvasAgg(fig)
    ax_d, ax_v = fig.subplots(1, 2)
    for label in comp.delta_d:
        ax_d.plot(comp.time, comp.delta_d[label], label=label)
        ax_v.plot(comp.time, comp.delta_vc[label], label=label)
    panels = (
        (ax_d, "Delta D(t) = D point - D quad", "Delta D (flock diameter, length)"),
        (ax_v, "Delta VC(t) = VC point - VC quad", "Delta VC (velocity convergence)"),
    )
    for ax, name, ylabel in panels:
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(xlabel="time", ylabel=ylabel, title=name)
        ax.grid(alpha=0.3)
    ax_d.legend()
    fig.tight_layout()
    return fig
