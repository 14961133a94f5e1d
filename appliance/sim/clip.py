"""The fake array's clip: the simulated bean-drop task rendered once, cached as JPEGs with its truth."""
from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import cv2

from appliance.cache import cache_dir
from appliance.config import ApplianceConfig
from appliance.geometry.rig import Rig
from appliance.render.scene import Look
from appliance.sim import Simulator
from appliance.sim.effects import CameraEffects
from appliance.sim.motion import motion as task
from appliance.sim.rigs import sim_rig


@dataclass
class Clip:
    """A pre-rendered bean-drop clip: per frame set the JPEG of every view and the truth."""

    cameras: tuple[str, ...]
    jpegs: list[list[bytes]]
    truths: list  # list[GroundTruth]
    fps: float


def render_clip(cfg: ApplianceConfig, rig: Rig | None = None, frames: int | None = None,
                use_cache: bool = True, progress=None, look: Look | None = None,
                effects: CameraEffects | None = None) -> Clip:
    """Render (or load from the cache) the fake array's clip of the bean-drop task; ``look`` and
    ``effects`` (sim/effects.py) change how the box and its cameras look (default: as always)."""
    # the images come from the exact simulated rig; a calibration file (e.g. a
    # perturbed one) only changes what the reconstruction believes
    true_rig = sim_rig(cfg.sim.arrays, cfg.sim.width, cfg.sim.height, cfg.sim.fov_deg)
    n = frames or cfg.source.fake.clip_frames
    fps = cfg.source.fake.fps
    parts = [cfg.sim.model_dump(), n, fps, 3]
    if look is not None or effects is not None:     # the default clip keeps its cache key
        parts += [repr(look), repr(effects)]
    key = hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:16]
    path = cache_dir() / f"clip-{key}.pkl"
    if use_cache and path.exists():
        try:
            with open(path, "rb") as f:
                return pickle.load(f)
        except Exception:  # a stale or truncated cache is simply re-rendered
            pass
    sim = Simulator(true_rig, effects=effects, seed=cfg.sim.seed)
    motion = task(cfg.sim.graspers, cfg.sim.seed, cfg.sim.marker)
    jpegs, truths = [], []
    for i in range(n):
        fs = sim.render(motion.scene(1.0 + i / fps), look or Look())
        jpegs.append([cv2.imencode(".jpg", v.image, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
                      for v in fs.views])
        truths.append(fs.truth)
        if progress and i % 30 == 0:
            progress(f"rendering the simulated box: {i}/{n} frame sets")
    sim.renderer.release()
    clip = Clip(tuple(true_rig.names), jpegs, truths, fps)
    if use_cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            with open(tmp, "wb") as f:
                pickle.dump(clip, f)
            tmp.replace(path)
        except OSError:
            pass  # a read-only cache only costs the render time next start
    return clip
