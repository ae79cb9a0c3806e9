"""Compare controllers on the same initial states (paper Sec. IV).

:func:`evaluate` runs every controller of a list on one scenario from identical
initial states (the seed's runs), and writes per controller its trajectories,
``metrics.json`` (with ``step_ms``), plus a combined CSV, the scenario's table in
the paper's layout (Markdown and CSV), bootstrap 95% intervals on every mean,
paired differences between controllers, the Fig. 3 curves and one animation per
controller of run 0.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from neuroflock.api import Result, check_config, save_result, simulate
from neuroflock.controllers import make_controller
from neuroflock.controllers.dnc import ENSEMBLE_SEP, member_models
from neuroflock.controllers.safety import SAFETY_SEP
from neuroflock.core.config import SAFETY_FILTERS, RunConfig
from neuroflock.core.errors import ConfigError, NeuroflockError
from neuroflock.core.io import atomic_path, write_json, write_text
from neuroflock.learning.modelio import read_meta, seed_blocks
from neuroflock.plants import make_plant
from neuroflock.scenarios import initial_state, scenario_of
from neuroflock.viz.animate import animate
from neuroflock.workflows.stats import bootstrap_mean, paired_difference

if TYPE_CHECKING:
    from matplotlib.figure import Figure

ANIMATION_FRAMES = 36
"""Frame budget of each evaluation animation (frames land on control steps)."""
ANIMATION_DPI = 40
"""Resolution of evaluation animations (240 x 240 pixels)."""
ANIMATION_FPS = 10
"""Playback rate of evaluation animations: 36 frames loop in about 3.6 s."""
BAND_PERCENTILES = (10.0, 90.0)
"""Fig. 3's band: these percentiles over runs at every control step."""


@dataclass(frozen=True)
class ControllerSpec:
    """A controller to evaluate: a registered name and, for ``dnc``, a model folder;
    ``safety``: a safety filter around it (``NAME@cbf``), empty for the run's own."""

    name: str
    model: str = ""
    safety: str = ""

    def config(self, cfg: RunConfig, **changes: Any) -> RunConfig:
        """``cfg`` flying this controller (its filter too, when it names one)."""
        if self.safety:
            changes["safety"] = dataclasses.replace(cfg.safety, filter=self.safety)
        return dataclasses.replace(cfg, controller=self.name, model=self.model, **changes)

    @property
    def label(self) -> str:
        return self._base_label + (f"{SAFETY_SEP}{self.safety}" if self.safety else "")

    @property
    def _base_label(self) -> str:
        if self.name != "dnc":
            return self.name
        # reproduce keeps each model in NAME/model beside its stage marker
        names = [
            path.parent.name if path.name == "model" else path.name
            for path in map(Path, member_models(self.model))
        ]
        return f"dnc-{ENSEMBLE_SEP.join(names)}"


def parse_controllers(text: str) -> list[ControllerSpec]:
    """Parse ``cmpc,dmpc,reynolds,dnc:MODEL[,dnc:MODEL2]``, each with ``@cbf`` optional."""
    specs = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        item, sep, safety = item.rpartition(SAFETY_SEP) if SAFETY_SEP in item else (item, "", "")
        if sep and safety not in SAFETY_FILTERS:
            raise ConfigError(
                f"unknown safety filter {safety!r} in {item + sep + safety!r} "
                f"(known: {', '.join(SAFETY_FILTERS)})"
            )
        name, _, model = item.partition(":")
        if name == "dnc" and not model:
            raise ConfigError("controller dnc needs a model: dnc:PATH")
        if name != "dnc" and model:
            raise ConfigError(f"only dnc takes a model, got {item!r}")
        specs.append(ControllerSpec(name, model, "" if safety == "none" else safety))
    if not specs:
        raise ConfigError("no controllers given")
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"controllers repeat: {', '.join(labels)}")
    return specs


def training_runs(model: str) -> set[tuple[int, int]]:
    """The (seed, run) pairs whose initial states a model's training data used (of
    every member of an ensemble ``A+B+C``)."""
    # The schema-checked document: seeds are ints (or lists of them) once read.
    used: set[tuple[int, int]] = set()
    for member in member_models(model):  # an ensemble: every member's data
        meta = read_meta(member)
        for block in seed_blocks((meta.get("data") or {}).get("seeds")):
            seed = int(block["seed"])
            used.update((seed, int(r)) for r in block["runs"])
    return used


def check_seeds(cfg: RunConfig, specs: list[ControllerSpec]) -> None:
    """Refuse evaluation seeds that a model's training data used (no test on train)."""
    wanted = {(cfg.seed, r) for r in range(cfg.first_run, cfg.first_run + cfg.runs)}
    for spec in specs:
        if spec.name != "dnc":
            continue
        clash = wanted & training_runs(spec.model)
        if clash:
            runs = sorted(r for _, r in clash)
            raise ConfigError(
                f"seed {cfg.seed} runs {runs[0]}..{runs[-1]} were used to train "
                f"{spec.model} ({len(clash)} runs): evaluate on another seed"
            )


def time_control_step(
    cfg: RunConfig, flocks: int = 1, repeats: int = 10
) -> tuple[list[float], Any]:
    """Wall-clock seconds of ``repeats`` jitted control steps of ``cfg.controller`` on
    ``flocks`` flocks (compile excluded), and the controller's last carry."""

    scen = scenario_of(cfg)
    ctrl, params = make_controller(cfg, scen)
    state = initial_state(dataclasses.replace(cfg, runs=flocks))
    state = state.replace(plant=make_plant(cfg.plant, scen.dim).init(state.pos, state.vel))
    step = jax.jit(ctrl.step)
    carry = jax.jit(ctrl.init)(params, state)
    acc, carry = step(params, state, carry)  # compile
    jax.block_until_ready(acc)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        acc, carry = step(params, state, carry)
        jax.block_until_ready(acc)
        times.append(time.perf_counter() - t0)
    return times, carry


def step_time_ms(cfg: RunConfig, flocks: int = 1, repeats: int = 10) -> float:
    """Median wall-clock ms of one jitted control step of ``cfg.controller`` (compile excluded)."""
    times, _ = time_control_step(cfg, flocks, repeats)
    return 1e3 * statistics.median(times)


TABLE_COLUMNS = {
    "flocking": [
        ("final_diameter_mean", "Avg converged diameter"),
        ("final_diameter_sd", "SD of converged diameter"),
        ("final_vc_mean", "Velocity convergence"),
        ("final_vc_sd", "SD of velocity convergence"),
        ("ic_count", "IC count"),
        ("ic_rate", "IC rate"),
        ("components_final_mean", "Components"),
        ("step_ms", "ms / step"),
    ],
    "obstacles": [
        ("oc_count", "OC count"),
        ("oc_rate", "OC rate"),
        ("ic_count", "IC count"),
        ("ic_rate", "IC rate"),
        ("target_arrived_fraction", "Reached target"),
        ("target_arrival_time_mean", "Arrival time"),
        ("final_diameter_mean", "Final diameter"),
        ("step_ms", "ms / step"),
    ],
    "predator": [
        ("pc_count", "PC count"),
        ("pc_rate", "PC rate"),
        ("ic_count", "IC count"),
        ("ic_rate", "IC rate"),
        ("min_predator_distance", "Min predator distance"),
        ("final_diameter_mean", "Final diameter"),
        ("step_ms", "ms / step"),
    ],
}


NO_GUARANTEE_MARK = " \u2020"
"""Marks a table row whose safety filter runs outside its assumptions (``guarantee = none``)."""


def _fmt(key: str, value: Any) -> str:
    if value is None:
        return "-"
    if key.endswith("_rate"):
        return f"{100 * value:.2f}%"
    if isinstance(value, int):
        return str(value)
    return f"{value:.4f}"


def markdown_table(rows: dict[str, dict[str, Any]], table: str) -> str:
    """A table of :data:`TABLE_COLUMNS` (paper layout) as Markdown: one row per controller.

    ``table``: the layout, a scenario's :attr:`~neuroflock.scenarios.Scenario.table_kind`.
    """
    cols = TABLE_COLUMNS[table]
    head = "| Model | " + " | ".join(title for _, title in cols) + " |"
    sep = "|---|" + "---|" * len(cols)
    body = [
        f"| {label}{NO_GUARANTEE_MARK if m.get('guarantee') == 'none' else ''} | "
        + " | ".join(_fmt(k, m.get(k)) for k, _ in cols)
        + " |"
        for label, m in rows.items()
    ]
    notes = {m.get("guarantee_why") for m in rows.values() if m.get("guarantee") == "none"}
    mark = NO_GUARANTEE_MARK.strip()
    foot = [f"\n{mark} no guarantee from the safety filter: {w}" for w in notes]
    return "\n".join([head, sep, *body]) + "\n" + "".join(f"{f}\n" for f in sorted(foot))


def csv_text(rows: dict[str, dict[str, Any]]) -> str:
    """All scalar metrics, one row per controller."""
    keys: list[str] = []
    for m in rows.values():
        keys += [k for k in m if k not in keys]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["controller", *keys])
    for label, m in rows.items():
        writer.writerow([label, *(m.get(k, "") for k in keys)])
    return buf.getvalue()


def curves_figure(results: dict[str, Result], out_stem: Path) -> list[Path]:
    """Fig. 3 (:func:`curves_plot`) as ``out_stem.png`` and ``out_stem.svg``."""
    fig = curves_plot(results)
    paths = []
    for suffix in (".png", ".svg"):
        path = out_stem.with_suffix(suffix)

        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=suffix[1:], dpi=110)
        paths.append(path)
    return paths


def curves_plot(results: dict[str, Result]) -> Figure:
    """Fig. 3: diameter and VC over time, one line per controller.

    The line is the mean over runs (what the tables report); the band spans the
    :data:`BAND_PERCENTILES` of the runs at each control step. A percentile band, not
    mean +- SD: on the log VC axis mean - SD is often <= 0, which cannot be drawn and
    left vertical stripes, and a skewed spread of runs is shown as it is.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lo_q, hi_q = BAND_PERCENTILES
    fig = Figure(figsize=(10, 4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    for label, res in results.items():
        c = res.metrics.curves
        t = c["time"]
        for ax, key in zip(axes, ("diameter", "vc"), strict=True):
            mean, per_run = c[f"{key}_mean"], np.asarray(c[key], dtype=float)
            # Steps skipped by the metrics' curve stride are NaN for every run: drop them.
            ok = np.isfinite(mean)
            (line,) = ax.plot(t[ok], mean[ok], label=label)
            lo, hi = np.nanpercentile(per_run[:, ok], [lo_q, hi_q], axis=0)
            # The VC axis is logarithmic: never hand it a non-positive edge (a run with
            # VC exactly 0 would otherwise draw a stripe down to -inf); such steps get
            # no band rather than a made-up floor.
            drawable = lo > 0 if key == "vc" else np.isfinite(lo)
            ax.fill_between(t[ok], lo, hi, where=drawable, alpha=0.2, color=line.get_color(), lw=0)
    axes[0].set(xlabel="time", ylabel="flock diameter", title="Diameter")
    axes[1].set(
        xlabel="time", ylabel="velocity convergence (log scale)", title="Velocity convergence"
    )
    fig.suptitle(f"lines: mean over runs; bands: {lo_q:g}-{hi_q:g}% of runs", fontsize=9)
    axes[1].set_yscale("log")
    axes[0].legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


@dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate` produced: per-controller results and the files written."""

    config: RunConfig
    results: dict[str, Result]
    rows: dict[str, dict[str, Any]]
    stats: dict[str, Any]
    out: Path


def evaluate(
    cfg: RunConfig,
    specs: list[ControllerSpec],
    out: str | Path,
    *,
    animate_run: int | None = 0,
    progress: Callable[[str], Callable[[int], None] | None] | None = None,
    time_steps: bool = True,
) -> Evaluation:
    """Run every controller in ``specs`` on ``cfg``'s scenario from the same initial states.

    Args:
      cfg: scenario, agents, runs, time and seed (its ``controller`` is ignored).
      specs: the controllers.
      out: output folder.
      animate_run: which run to animate per controller (None: no animations).
      progress: ``progress(label)`` returns a per-step callback for that controller.
      time_steps: measure each controller's ms per control step (``step_ms``; it
        compiles a one-flock step per controller); False records None.
    """
    out = Path(out)
    check_seeds(cfg, specs)
    cfgs = {}
    for spec in specs:
        cfgs[spec.label] = check_config(spec.config(cfg))
    results: dict[str, Result] = {}
    rows: dict[str, dict[str, Any]] = {}
    for label, c in cfgs.items():
        res = simulate(c, progress=progress(label) if progress else None)
        results[label] = res
        summary = res.summary()
        summary["step_ms"] = step_time_ms(c, flocks=1) if time_steps else None
        summary["controller"] = label
        rows[label] = summary
        save_result(res, out / label)
        write_json(out / label / "metrics.json", summary)
        if animate_run is not None and res.nonfinite is None:
            animate(
                res.trajectory,
                animate_run,
                out / label / "animation.gif",
                has_target=scenario_of(c).has_target,
                title=f"{c.scenario.name} / {label}",
                progress=False,
                # Small enough to embed in one self-contained report: about 0.4 MB for
                # 30 agents (334 frames at dpi 80 with 15-frame trails were 5.5 MB; 60
                # frames at dpi 45, 0.65 MB).
                max_frames=ANIMATION_FRAMES,
                dpi=ANIMATION_DPI,
                fps=ANIMATION_FPS,
                trail=5,
            )
    broken = [
        f"{label}: {r.nonfinite_message(out / label)}"
        for label, r in results.items()
        if r.nonfinite is not None
    ]
    if broken:
        # Every controller's runs are saved; tables over runs of unequal length would lie.
        raise NeuroflockError("; ".join(broken))
    stats = run_statistics(results)
    write_json(out / "stats.json", stats)
    write_text(out / "metrics.csv", csv_text(rows))
    write_text(out / "table.md", markdown_table(rows, scenario_of(cfg).table_kind))
    write_text(out / "table.csv", _table_csv(rows, scenario_of(cfg).table_kind))
    curves_figure(results, out / "fig3_curves")
    write_json(out / "evaluation.json", {"rows": rows, "stats": stats})
    return Evaluation(cfg, results, rows, stats, out)


def _table_csv(rows: dict[str, dict[str, Any]], table: str) -> str:
    cols = TABLE_COLUMNS[table]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["Model", *(t for _, t in cols)])
    for label, m in rows.items():
        w.writerow([label, *(m.get(k) for k, _ in cols)])
    return buf.getvalue()


PER_RUN_KEYS = ("final_diameter", "final_vc", "min_distance", "ic_count")


def run_statistics(results: dict[str, Result]) -> dict[str, Any]:
    """Bootstrap 95% intervals of per-run means and paired differences between controllers."""
    stats: dict[str, Any] = {"means": {}, "paired": {}}
    for label, res in results.items():
        pr = res.metrics.per_run
        stats["means"][label] = {
            k: bootstrap_mean(pr[k]).as_dict() for k in PER_RUN_KEYS if k in pr
        }
    labels = list(results)
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            pa, pb = results[a].metrics.per_run, results[b].metrics.per_run
            stats["paired"][f"{a} - {b}"] = {
                k: paired_difference(pa[k], pb[k]).as_dict() for k in ("final_diameter", "final_vc")
            }
    return stats
