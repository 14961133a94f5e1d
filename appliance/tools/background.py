"""`appliance background capture`: the box reconstructed from the array's own views, written
where ``render.background`` can name it.

A few synced frame sets from the config's source, the graspers found in every view by the
detector (its whole-frame pass) and masked out, per view the median of what is left; then
multi-view stereo over the calibrated views (``appliance/reconstruct/background``) and one
textured mesh in the rig frame, as GLB. A running daemon whose ``render.background`` names
the file draws the new one within a second of it being written.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from appliance.config import ApplianceConfig
from appliance.errors import ConfigError
from appliance.pipeline.build import build_detector, build_rig, build_source
from appliance.reconstruct.background import BackgroundCapture, reconstruct_background, save_background
from appliance.reconstruct.background.views import clean_views, take_framesets


def background_path(cfg: ApplianceConfig, out: str | None) -> Path:
    """Where the capture goes: ``out``, else the file ``render.background`` names."""
    if out:
        return Path(out)
    if cfg.render.background == "sim":
        raise ConfigError("render.background is \"sim\": give --out FILE.glb, and set render.background "
                          "to that file for the daemon to draw it")
    return cfg.resolve(cfg.render.background)


def take_views(cfg: ApplianceConfig, detect_tools: bool = True,
               progress: Callable[[str], None] | None = None):
    """(rig, V images, V masks): the box without the tools from ``background.frames`` frame sets."""
    b = cfg.background
    rig = build_rig(cfg)
    source, clip = build_source(cfg)
    detect = None
    if detect_tools:
        # the whole frame in every view, every frame set: no tracks to guide windows here
        whole = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"full_every": 1})})
        detect = build_detector(whole, clip, rig)
    source.open()
    try:
        images, masks = take_framesets(source, detect, b.frames, b.spacing_s, b.tool_margin_px,
                                       progress=progress, cameras=rig.names)
    except ValueError as exc:
        raise ConfigError(f"background: {exc}; calibrate the cameras the source names") from None
    finally:
        source.close()
    if not images:
        raise ConfigError(f"source.type = {cfg.source.type!r} gave no frame sets for the background")
    ims, ms = clean_views(images, masks)
    return rig, ims, ms


def capture(cfg: ApplianceConfig, out: str | None = None, detect_tools: bool = True,
            progress: Callable[[str], None] | None = None) -> tuple[Path, BackgroundCapture, dict]:
    """Take the views, reconstruct, write the GLB; returns (path, capture, timings in s)."""
    path = background_path(cfg, out)
    if path.suffix.lower() != ".glb":
        raise ConfigError(f"{path}: the background is written as GLB (mesh and texture in one file); "
                          "name a .glb file")
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rig, images, masks = take_views(cfg, detect_tools, progress)
    t1 = time.perf_counter()
    cap = reconstruct_background(rig, images, masks, cfg.background, progress=progress)
    t2 = time.perf_counter()
    save_background(cap, path)
    t3 = time.perf_counter()
    return path, cap, {"frames": t1 - t0, "reconstruct": t2 - t1, "write": t3 - t2, "total": t3 - t0}
