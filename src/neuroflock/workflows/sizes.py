"""Metrics and step time against flock size (issue: 30, 35, 100, 1000 agents).

Every controller flies the same seeded initial states at each size (the initial box
grows with sqrt(n), keeping 30 agents' density). CMPC runs its pair terms on
neighbour lists in large flocks (O(n K) per solver iteration; docs/mpc.md, "Large
flocks") and DMPC is O(n N) per iteration, so both fly up to ``mpc_max_agents``
(:data:`MPC_MAX_AGENTS`); above it they are skipped and the table says so, rather than
silently missing (the lists' build and DMPC's neighbour search are still n^2 once per
control step). Step time is the median of jitted control steps
on one flock, compile excluded (:func:`neuroflock.workflows.evaluate.step_time_ms`).
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from neuroflock.api import check_config, simulate
from neuroflock.core.config import RunConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import write_json, write_text
from neuroflock.workflows.evaluate import ControllerSpec, check_seeds, step_time_ms

SIZE_KEYS = (
    "final_diameter_mean",
    "final_diameter_sd",
    "final_vc_mean",
    "ic_count",
    "ic_rate",
    "components_final_mean",
    "min_distance",
)
MPC_NAMES = ("cmpc", "dmpc")
MPC_MAX_AGENTS = 1000
"""Largest flock CMPC and DMPC fly in the sweep: both are O(n) per solver iteration
(CMPC on neighbour lists), and n^2 once per control step is still cheap at 1000."""


@dataclasses.dataclass(frozen=True)
class SweepLimits:
    """What bounds a :func:`size_sweep`'s cost.

    Attributes:
      mpc_max_agents: CMPC/DMPC are skipped above this size (recorded as skipped).
      large_runs: flocks per controller at sizes of at least ``large_from`` agents.
      large_from: from this size on, ``large_runs`` flocks instead of the config's runs.
      repeats: timed control steps per (controller, size).
    """

    mpc_max_agents: int = MPC_MAX_AGENTS
    large_runs: int = 2
    large_from: int = 500
    repeats: int = 5


def size_sweep(
    cfg: RunConfig,
    specs: Sequence[ControllerSpec],
    sizes: Sequence[int],
    out: str | Path,
    *,
    limits: SweepLimits = SweepLimits(),
    progress: Callable[..., Callable[[int], None] | None] | None = None,
) -> list[dict[str, Any]]:
    """Run every controller at every flock size; write ``sizes.json`` and ``sizes.md``.

    Args:
      cfg: scenario, runs (per size below ``large_from``), time and seed.
      specs: the controllers.
      sizes: agents per flock, e.g. ``(30, 35, 100, 1000)``.
      out: output folder.
      limits: the MPC size cap, the flocks of large sizes and the timed steps
        (:class:`SweepLimits`).
      progress: ``progress(label)`` returns a per-step callback for one (size,
        controller) run, e.g. a :class:`~neuroflock.core.progress.ControllerBars`.
    Returns:
      One row per (size, controller): the metrics of :data:`SIZE_KEYS`, ``step_ms``
      (median ms per control step, one flock), ``runs``, or ``skipped`` with a reason.
    """
    if not sizes or min(sizes) < 2:
        raise ConfigError(f"flock sizes must be at least 2 agents, got {list(sizes)}")
    check_seeds(cfg, list(specs))
    rows: list[dict[str, Any]] = []
    for n in sizes:
        runs = limits.large_runs if n >= limits.large_from else cfg.runs
        for spec in specs:
            row: dict[str, Any] = {"agents": int(n), "controller": spec.label, "runs": runs}
            if spec.name in MPC_NAMES and n > limits.mpc_max_agents:
                row["skipped"] = (
                    f"{spec.name} above {limits.mpc_max_agents} agents (n^2 once per control step)"
                )
                rows.append(row)
                continue
            c = spec.config(
                cfg,
                runs=runs,
                scenario=dataclasses.replace(cfg.scenario, agents=int(n)),
            )
            c = check_config(c)
            step = progress(f"{n} agents, {spec.label}") if progress else None
            summary = simulate(c, progress=step).summary()
            row.update({k: summary.get(k) for k in SIZE_KEYS})
            row["step_ms"] = step_time_ms(c, flocks=1, repeats=limits.repeats)
            rows.append(row)
    out = Path(out)
    write_json(out / "sizes.json", {"config": dataclasses.asdict(cfg), "rows": rows})
    write_text(out / "sizes.md", sizes_markdown(rows))
    sizes_figure(rows, out / "sizes_ms.png")
    return rows


def sizes_figure(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """ms per control step against agents, one line per controller, log-log (the
    skipped sizes leave gaps); with a dashed O(n) guide through the smallest time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=110)
    labels = list(dict.fromkeys(r["controller"] for r in rows))
    timed = [r for r in rows if "skipped" not in r and r.get("step_ms")]
    for label in labels:
        pts = sorted((r["agents"], r["step_ms"]) for r in timed if r["controller"] == label)
        if pts:
            n, ms = zip(*pts, strict=True)
            ax.plot(n, ms, marker="o", label=label)
    if timed:
        n0 = min(r["agents"] for r in timed)
        m0 = min(r["step_ms"] for r in timed if r["agents"] == n0)
        n1 = max(r["agents"] for r in timed)
        ax.plot([n0, n1], [m0, m0 * n1 / n0], "k--", lw=0.8, label="O(n) guide")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("agents per flock")
    ax.set_ylabel("ms per control step (one flock)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def sizes_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The sweep as a Markdown table, one line per (agents, controller)."""
    buf = io.StringIO()
    buf.write("| Agents | Model | Runs | Diameter | SD | VC | IC rate | Components | ms / step |\n")
    buf.write("|---|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        if "skipped" in r:
            buf.write(f"| {r['agents']} | {r['controller']} | - | skipped: {r['skipped']} |||||\n")
            continue
        buf.write(
            f"| {r['agents']} | {r['controller']} | {r['runs']} | "
            f"{r['final_diameter_mean']:.2f} | {r['final_diameter_sd']:.2f} | "
            f"{r['final_vc_mean']:.4f} | {100 * r['ic_rate']:.2f}% | "
            f"{r['components_final_mean']:.2f} | {r['step_ms']:.3f} |\n"
        )
    return buf.getvalue()
