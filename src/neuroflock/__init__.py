"""neuroflock: learn symmetric, distributed flocking controllers from a centralized MPC.

The public API mirrors the CLI: :func:`simulate` runs a config, :func:`save_result`
writes its files, :func:`load_config` reads a TOML config.
"""

from neuroflock._version import __version__
from neuroflock.api import Result, save_result, simulate, trajectory_metrics
from neuroflock.config import (
    PlantConfig,
    ReynoldsConfig,
    RunConfig,
    ScenarioConfig,
    load_config,
    override,
)
from neuroflock.errors import NeuroflockError

__all__ = [
    "NeuroflockError",
    "PlantConfig",
    "Result",
    "ReynoldsConfig",
    "RunConfig",
    "ScenarioConfig",
    "__version__",
    "load_config",
    "override",
    "save_result",
    "simulate",
    "trajectory_metrics",
]
