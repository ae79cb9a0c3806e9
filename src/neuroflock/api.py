"""The Python API; the CLI is a thin layer over these functions.

>>> from neuroflock import RunConfig, simulate
>>> result = simulate(RunConfig(runs=4, time=30.0))
>>> result.metrics.summary()["final_diameter_mean"]  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuroflock.controllers import controller_names, make_controller
from neuroflock.controllers.guarantee import guarantee_entries, warn_without_guarantee
from neuroflock.controllers.perturb import unwrap
from neuroflock.controllers.safety import SafetyFiltered, safety_summary
from neuroflock.core.config import RunConfig, dumps_toml, to_dict, validate
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import save_trajectory, write_json, write_text
from neuroflock.core.trajectory import Trajectory
from neuroflock.core.version import __version__
from neuroflock.plants import make_plant
from neuroflock.scenarios import initial_state, scenario_of, world_metric_inputs
from neuroflock.simulation import make_dynamics, run_closed_loop
from neuroflock.spatial.metrics import Metrics, MetricSettings, PairwiseStream, compute_metrics


@dataclass(frozen=True)
class Result:
    """A simulated batch: its config, trajectories and metrics.

    When the run's state went non-finite, :attr:`nonfinite` says where (see
    :class:`~neuroflock.core.trajectory.Trajectory`): the trajectory stops before that
    control step and the metrics describe that finite part, every flock over the
    same ``nonfinite["step"]`` control steps (the flocks that stayed finite are not
    run further: the batch advances together).
    """

    config: RunConfig
    trajectory: Trajectory
    metrics: Metrics

    @property
    def nonfinite(self) -> dict[str, Any] | None:
        """``{"step": k, "flocks": [...]}`` if the run stopped at a non-finite state."""
        return self.trajectory.nonfinite

    def summary(self) -> dict[str, Any]:
        """``metrics.json`` content: run identification plus the metric summary.

        ``control_steps`` is the run's requested number; a stopped run adds
        ``nonfinite`` (its metrics cover control steps ``0..step-1``); a filtered run
        adds ``guarantee`` (``proved`` or ``none``) and ``guarantee_why``.
        """
        c = self.config
        head = {
            "scenario": c.scenario.name,
            "controller": c.controller,
            "agents": c.scenario.agents,
            "runs": c.runs,
            "time": c.time,
            "control_steps": c.control_steps,
            "seed": c.seed,
            "version": __version__,
            **guarantee_entries(c),
        }
        if self.nonfinite is not None:
            head["nonfinite"] = self.nonfinite
        return {**head, **{k: v for k, v in self.metrics.summary().items() if k not in head}}

    def nonfinite_message(self, out: str | Path | None = None) -> str | None:
        """One line naming the control step and flocks that went non-finite (or None).

        ``out``: where the finite part was saved, to say so.
        """
        nf = self.nonfinite
        if nf is None:
            return None
        c, k, flocks = self.config, nf["step"], nf["flocks"]
        who = f"flock{'s' if len(flocks) > 1 else ''} {', '.join(map(str, flocks))}"
        if c.first_run:
            who += f" (run{'s' if len(flocks) > 1 else ''} "
            who += f"{', '.join(str(c.first_run + b) for b in flocks)})"
        t = k * c.plant.control_dt
        kept = f"; saved its {k} finite control steps in {str(out)!r}" if out else ""
        return (
            f"the state of {who} went non-finite (NaN or inf) at control step {k} of "
            f"{c.control_steps} (t = {t:g}), so the run stopped there{kept}"
        )


def trajectory_metrics(
    traj: Trajectory, cfg: RunConfig, pairwise: dict[str, Any] | None = None
) -> Metrics:
    """Metrics of ``traj`` at control steps, with the thresholds of ``cfg``'s scenario;
    ``pairwise``: its pair statistics if already counted (a
    :class:`~neuroflock.spatial.metrics.PairwiseStream` of the run, None if incomplete)."""
    s = cfg.scenario
    scen = scenario_of(cfg)
    metrics = compute_metrics(
        traj.control_pos(),
        traj.control_vel(),
        pairwise=pairwise,
        **world_metric_inputs(scen, traj),
        settings=MetricSettings(
            dmin=s.dmin,
            dpred_min=s.dpred_min,
            r=s.r,
            target_radius=s.target_radius,
            control_dt=cfg.plant.control_dt,
        ),
    )
    if scen.metrics is None:
        return metrics
    extra = {str(k): float(v) for k, v in scen.metrics(traj, s).items()}
    return dataclasses.replace(metrics, extra=extra)


def check_config(cfg: RunConfig) -> RunConfig:
    """Validate ranges and names (scenario, controller, plant) before any work starts."""

    validate(cfg)
    scen = scenario_of(cfg)
    if cfg.controller not in controller_names():
        raise ConfigError(
            f"unknown controller {cfg.controller!r} (known: {', '.join(controller_names())})"
        )
    make_plant(cfg.plant, scen.dim)
    return cfg


def simulate(cfg: RunConfig, progress: Callable[[int], None] | None = None) -> Result:
    """Run ``cfg.runs`` flocks of ``cfg.scenario`` under ``cfg.controller`` for ``cfg.time``.

    Args:
      cfg: the run's config (validated here).
      progress: called with the number of control steps completed, chunk by chunk.
    Returns:
      A :class:`Result` with the trajectory that ``cfg.record`` keeps (every time step
      by default) and the metrics of every control step. A run
      whose state goes non-finite stops at that control step and is returned, with
      :attr:`Result.nonfinite` set and metrics of its finite part (callers decide
      whether that is an error: the CLI saves it, then exits with status 2).
    Raises:
      ConfigError: for a bad config, or a state non-finite in the very first control
        step (nothing finite to return).
    """
    check_config(cfg)
    warn_without_guarantee(cfg)  # a filter outside its proof says so before it runs
    scen = scenario_of(cfg)
    controller, params = make_controller(cfg, scen)
    plant = make_plant(cfg.plant, scen.dim)
    dyn = make_dynamics(plant, scen, cfg.scenario.predator_factor)
    state = initial_state(cfg)
    rec = cfg.record
    # The runner keeps every control step for the metrics; the record thins after them.
    keep = plant.eta if rec.final_only else rec.every
    s = cfg.scenario
    # Pairs are counted in a thread while the loop runs (the costly part of the metrics).
    pairs = PairwiseStream(cfg.control_steps + 1, s.agents, s.dmin, s.r)
    try:
        traj, carry = run_closed_loop(
            controller,
            params,
            state,
            dyn,
            cfg.control_steps,
            progress=progress,
            keep=keep,
            on_states=pairs.add,
            return_carry=True,
        )
    finally:
        pairwise = pairs.result()
    if traj.control_steps == 0:  # nonfinite at step 0: no finite step to measure or keep
        flocks = ", ".join(map(str, traj.nonfinite["flocks"])) if traj.nonfinite else "?"
        raise ConfigError(
            f"the state of flock(s) {flocks} went non-finite (NaN or inf) in the first "
            "control step: check the config's gains, limits and time step"
        )
    metrics = trajectory_metrics(traj, cfg, pairwise=pairwise)
    filtered, carry = unwrap(controller, carry)
    if isinstance(filtered, SafetyFiltered):
        # The filter's counts (steps modified, change of acceleration, fallbacks).
        extra = {**metrics.extra, **safety_summary(carry[1])}
        metrics = dataclasses.replace(metrics, extra=extra)
    return Result(cfg, traj.thinned(rec.every, rec.final_only), metrics)


def save_result(result: Result, out: str | Path) -> Path:
    """Write ``trajectories.npz``, ``metrics.json`` and ``config.toml`` into ``out``.

    A stopped run is saved too (its finite part), with its ``nonfinite`` marker in
    the trajectory file's metadata and in ``metrics.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_trajectory(out / "trajectories.npz", result.trajectory, to_dict(result.config))
    write_text(out / "config.toml", dumps_toml(result.config))
    write_json(out / "metrics.json", result.summary())
    return out
