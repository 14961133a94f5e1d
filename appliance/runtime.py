"""Builds the parts the config describes: the rig, the camera source."""
from __future__ import annotations

from .config import ApplianceConfig
from .rig import Rig, load_rig


def build_rig(cfg: ApplianceConfig) -> Rig:
    """The calibration file if the config names one, else the simulator's exact rig."""
    if cfg.calibration.file:
        return load_rig(cfg.resolve(cfg.calibration.file))
    from .sim.rigs import sim_rig

    return sim_rig(cfg.sim.arrays, cfg.sim.width, cfg.sim.height, cfg.sim.fov_deg)
