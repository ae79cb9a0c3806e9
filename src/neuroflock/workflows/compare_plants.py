"""Paper Sec. V / Fig. 5: does a controller fly quadrotors as well as point masses?

Every controller flies the same initial states twice, once on the 3D point mass it
was designed (or trained) on and once on quadrotors with the cascaded PID; the
signed differences of the run-averaged curves

.. math::
   \\Delta D(t) = \\overline{D}_{point}(t) - \\overline{D}_{quad}(t), \\qquad
   \\Delta VC(t) = \\overline{VC}_{point}(t) - \\overline{VC}_{quad}(t)

are plotted (Fig. 5), and their mean absolute values tabulated with the number of
runs, and bias-corrected with a 95% bootstrap interval over runs
(:func:`mean_abs_estimate`). The paper claims the DNC's differences stay closer to
zero than CMPC's.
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
    table: dict[str, dict[str, Any]]


def deltas(point: Result, quad: Result) -> tuple[np.ndarray, np.ndarray]:
    """Signed ``(Delta D(t), Delta VC(t))`` over control steps, averaged over runs."""
    cp, cq = point.metrics.curves, quad.metrics.curves
    return cp["diameter_mean"] - cq["diameter_mean"], cp["vc_mean"] - cq["vc_mean"]


def mean_abs_estimate(
    per_run: np.ndarray, *, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float, float]:
    """``(estimate, lo, hi)`` of ``mean_t |E delta(t)|``, bias-corrected, with its 95%
    basic bootstrap interval over runs.

    ``per_run``: signed per-run differences ``(runs, steps)`` (NaN at steps the metrics
    skipped). Runs are resampled as wholes because run i on point masses and run i on
    quadrotors start from the same state.

    Why not the plug-in ``mean_t |mean_runs delta(t)|`` with a percentile interval: the
    absolute value of a noisy mean is biased upward (where the true curve is near zero,
    noise alone makes it positive), and every bootstrap replicate adds that bias once
    more, so the replicates sit above the plug-in value and their percentile interval
    can miss it altogether (CMPC in Fig. 5: 0.1430 with [0.1431, 0.2469]). The bootstrap
    measures the bias, ``b = median(replicates) - plug-in``; the estimate is ``plug-in -
    b`` and the interval the basic one, ``[2 plug-in - q97.5, 2 plug-in - q2.5]``, both
    clipped at 0 (a mean of absolute values is never negative). The median lies between
    the quantiles, so the interval always contains the estimate. The plug-in value
    itself is what the figure shows (``mean_abs_delta_*`` in ``fig5.json``).
    """
    x = np.asarray(per_run, dtype=np.float64)
    # Steps the metrics skipped are NaN in every run: drop them (no empty-slice means).
    x = x[:, np.isfinite(x).all(axis=0)]
    if x.size == 0:
        nan = float("nan")
        return nan, nan, nan
    plug_in = float(np.abs(x.mean(axis=0)).mean())
    rng = np.random.default_rng(seed)
    stats = np.empty(samples)
    # Chunks keep the resampled (chunk, runs, steps) array small for long runs.
    chunk = 100
    for start in range(0, samples, chunk):
        idx = rng.integers(0, x.shape[0], size=(min(chunk, samples - start), x.shape[0]))
        stats[start : start + len(idx)] = np.abs(x[idx].mean(axis=1)).mean(axis=1)
    q_lo, median, q_hi = np.percentile(stats, [2.5, 50.0, 97.5])
    return (
        max(0.0, 2 * plug_in - float(median)),
        max(0.0, 2 * plug_in - float(q_hi)),
        max(0.0, 2 * plug_in - float(q_lo)),
    )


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
    table: dict[str, dict[str, Any]] = {}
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
            # The model folder as given (the report's header reads its provenance).
            **({"model": spec.model} if spec.model else {}),
            "mean_abs_delta_d": float(np.nanmean(np.abs(dd))),
            "mean_abs_delta_vc": float(np.nanmean(np.abs(dvc))),
            # Added keys (older fig5.json files lack them): the runs behind each mean
            # and 95% intervals over them, so the report can say how sure each is.
            "runs": int(cp["diameter"].shape[0]),
            **_corrected("mean_abs_delta_d", cp["diameter"] - cq["diameter"]),
            **_corrected("mean_abs_delta_vc", cp["vc"] - cq["vc"]),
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


def _corrected(key: str, per_run: np.ndarray) -> dict[str, Any]:
    """``KEY_corrected`` (the bias-corrected estimate) and ``KEY_ci95`` (its interval):
    :func:`mean_abs_estimate`. Files written before it have a ``KEY_ci95`` of the
    plug-in's percentile interval and no ``KEY_corrected``; the report shows none of
    those intervals."""
    est, lo, hi = mean_abs_estimate(per_run)
    return {f"{key}_corrected": est, f"{key}_ci95": [lo, hi]}


def markdown(table: dict[str, dict[str, Any]]) -> str:
    """fig5.md: per controller the curves' mean |Delta|, bias-corrected with its 95%
    interval (:func:`mean_abs_estimate`; '-' where a table predates it)."""

    def corrected(t: dict[str, Any], key: str, digits: int) -> str:
        est, ci = t.get(f"{key}_corrected"), t.get(f"{key}_ci95")
        if est is None or not isinstance(ci, list) or len(ci) != 2:
            return "-"
        return f"{est:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"

    rows = [
        "| Controller | mean abs Delta D | bias-corrected [95% CI] | mean abs Delta VC | "
        "bias-corrected [95% CI] | D point | D quad |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, t in table.items():
        rows.append(
            f"| {label} | {t['mean_abs_delta_d']:.4f} | {corrected(t, 'mean_abs_delta_d', 4)} | "
            f"{t['mean_abs_delta_vc']:.5f} | {corrected(t, 'mean_abs_delta_vc', 5)} | "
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
