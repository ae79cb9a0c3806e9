"""neuroflock: learn symmetric, distributed flocking controllers from a centralized MPC.

The public API mirrors the CLI: :func:`simulate` runs a config, :func:`save_result`
writes its files, :func:`load_config` reads a TOML config.
"""

from neuroflock.api import Result, save_result, simulate, trajectory_metrics
from neuroflock.core.config import (
    PlantConfig,
    ReynoldsConfig,
    RunConfig,
    ScenarioConfig,
    load_config,
    override,
)
from neuroflock.core.errors import NeuroflockError
from neuroflock.core.version import __version__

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
