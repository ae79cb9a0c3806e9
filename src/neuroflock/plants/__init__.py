"""Plants behind one interface: ``advance(state, acc) -> (state, pos_seq, vel_seq)``."""

from __future__ import annotations

from neuroflock.core.config import PlantConfig
from neuroflock.core.errors import ConfigError
from neuroflock.plants.point_mass import PointMass
from neuroflock.plants.quadrotor import Quadrotor, QuadState, check_quad_config


def make_plant(cfg: PlantConfig, dim: int) -> PointMass | Quadrotor:
    """The plant named ``cfg.kind`` in ``dim`` dimensions (the quadrotor is 3D only)."""
    if cfg.kind == "point":
        return PointMass(dim=dim, dt=cfg.dt, eta=cfg.eta, vmax=cfg.vmax, amax=cfg.amax)
    if cfg.kind == "quadrotor":
        if dim != 3:
            raise ConfigError(
                f"plant quadrotor needs a 3D scenario (e.g. basic3d), this one is {dim}D"
            )
        return Quadrotor(
            dt=cfg.dt, eta=cfg.eta, vmax=cfg.vmax, amax=cfg.amax, quad=check_quad_config(cfg.quad)
        )
    raise ConfigError(f"unknown plant {cfg.kind!r} (known: point, quadrotor)")


__all__ = ["PointMass", "QuadState", "Quadrotor", "make_plant"]
