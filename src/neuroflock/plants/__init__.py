"""Plants behind one interface: ``advance(state, acc) -> (state, pos_seq, vel_seq)``."""

from __future__ import annotations

from neuroflock.config import PlantConfig
from neuroflock.errors import ConfigError
from neuroflock.plants.point_mass import PointMass


def make_plant(cfg: PlantConfig, dim: int) -> PointMass:
    """The plant named ``cfg.kind`` in ``dim`` dimensions."""
    if cfg.kind == "point":
        return PointMass(dim=dim, dt=cfg.dt, eta=cfg.eta, vmax=cfg.vmax, amax=cfg.amax)
    raise ConfigError(f"unknown plant {cfg.kind!r} (known: point)")


__all__ = ["PointMass", "make_plant"]
