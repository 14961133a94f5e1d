"""Builds the parts a config describes: the rig, the camera source, the detector."""
from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import cv2

from .config import ApplianceConfig
from .errors import ConfigError
from .rig import Rig, load_rig


def build_rig(cfg: ApplianceConfig) -> Rig:
    """The calibration file if the config names one, else the simulator's exact rig."""
    if cfg.calibration.file:
        return load_rig(cfg.resolve(cfg.calibration.file))
    from .sim.rigs import sim_rig

    return sim_rig(cfg.sim.arrays, cfg.sim.width, cfg.sim.height, cfg.sim.fov_deg)


@dataclass
class Clip:
    """A pre-rendered bean-drop clip: per frame set the JPEG of every view and the truth."""

    cameras: tuple[str, ...]
    jpegs: list[list[bytes]]
    truths: list  # list[GroundTruth]
    fps: float


def cache_dir() -> Path:
    base = os.environ.get("CACHE_DIRECTORY") or os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "easyvis"


def render_clip(cfg: ApplianceConfig, rig: Rig | None = None, frames: int | None = None,
                use_cache: bool = True, progress=None) -> Clip:
    """Render (or load from the cache) the fake array's clip of the bean-drop task."""
    from .sim import Simulator
    from .sim.rigs import sim_rig

    # the images come from the exact simulated rig; a calibration file (e.g. a
    # perturbed one) only changes what the reconstruction believes
    true_rig = sim_rig(cfg.sim.arrays, cfg.sim.width, cfg.sim.height, cfg.sim.fov_deg)
    n = frames or cfg.source.fake.clip_frames
    fps = cfg.source.fake.fps
    key = hashlib.sha256(json.dumps([cfg.sim.model_dump(), n, fps, 3]).encode()).hexdigest()[:16]
    path = cache_dir() / f"clip-{key}.pkl"
    if use_cache and path.exists():
        try:
            with open(path, "rb") as f:
                return pickle.load(f)
        except Exception:  # a stale or truncated cache is simply re-rendered
            pass
    from .sim.motion import motion as task

    sim = Simulator(true_rig)
    motion = task(cfg.sim.graspers, cfg.sim.seed, cfg.sim.marker)
    jpegs, truths = [], []
    for i in range(n):
        fs = sim.render(motion.scene(1.0 + i / fps))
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


def build_source(cfg: ApplianceConfig, clip: Clip | None = None, realtime: bool = True):
    """The camera source of the config (drivers/), and the clip for the fake one."""
    kind = cfg.source.type
    if kind == "fake":
        from drivers.fake import FakeTrocarArray

        clip = clip or render_clip(cfg)
        f = cfg.source.fake
        src = FakeTrocarArray(clip.cameras, clip.jpegs, fps=f.fps, synced=f.synced,
                              clock_offset_ns={k: int(v * 1e6) for k, v in f.clock_offset_ms.items()},
                              jitter_ns=int(f.jitter_ms * 1e6), drop_rate=f.drop_rate, seed=f.seed,
                              realtime=realtime, size=(cfg.sim.width, cfg.sim.height),
                              bounce=f.replay == "bounce")
        return src, clip
    if kind == "replay":
        from drivers.replay import ReplaySource

        if not cfg.source.replay.path:
            raise ConfigError("source.replay.path: empty; set it to a folder written by `appliance record`")
        r = cfg.source.replay
        return ReplaySource(cfg.resolve(r.path), realtime=r.realtime and realtime, loop=r.loop), None
    if kind == "v4l2":
        return build_v4l2(cfg), None
    raise ConfigError(f"source.type: {kind!r} not supported")


def build_v4l2(cfg: ApplianceConfig):
    from drivers import sysfs
    from drivers.v4l2 import V4L2Camera, V4L2Source

    v = cfg.source.v4l2
    if not v.cameras:
        raise ConfigError("source.v4l2.cameras: empty; list each camera with a name and its serial "
                          "or USB port (see `appliance doctor`, which lists what is plugged in)")
    devices = sysfs.list_video_devices(root=v.sysfs_root)
    wanted = {}
    for c in v.cameras:
        if c.device:
            continue
        wanted[c.name] = f"serial={c.serial}" if c.serial else f"port={c.port}"
    slots = sysfs.assign_slots(devices, {"array": wanted}) if wanted else {"array": {}}
    cams = []
    for c in v.cameras:
        node = c.device or slots["array"][c.name].node
        cams.append(V4L2Camera(c.name, node, width=v.width, height=v.height, fps=v.fps, fourcc=v.fourcc,
                               exposure_us=v.exposure, gain=v.gain, serial=c.serial))
    sync = None
    if v.sync == "software":
        from drivers.sync import SoftwareSync

        sync = SoftwareSync([c.name for c in v.cameras], int(v.sync_tolerance_ms * 1e6))
    return V4L2Source(cams, sync=sync)


class OracleStage:
    """The oracle detector bound to a fake clip: frame set n -> the truth of the clip frame the
    fake array shows for it (``drivers.fake.clip_frame``)."""

    provider = "oracle"

    def __init__(self, clip: Clip, noise_px: float = 0.0, seed: int = 0, bounce: bool = True):
        from .oracle import OracleDetector

        self.clip = clip
        self.bounce = bounce            # as the fake array replays it (source.fake.replay)
        self.oracle = OracleDetector(noise_px, seed)

    def read(self, fs) -> list:
        return fs.images()

    def detect_frameset(self, fs) -> list[list]:
        from drivers.fake import clip_frame

        truth = self.clip.truths[clip_frame(fs.sequence, len(self.clip.truths), self.bounce)]
        return self.oracle.detect_truth(truth, [f is not None for f in fs.frames])

    def observe(self, rec) -> None:
        """The oracle needs no guidance."""


class ModelStage:
    """The ONNX pose model on the images of a frame set."""

    def __init__(self, detector):
        self.detector = detector
        self.provider = getattr(detector, "provider", "")
        self.full_passes = 0

    def read(self, fs) -> list:
        """Every view, decoded."""
        return fs.images()

    def detect_frameset(self, fs) -> list[list]:
        self.full_passes += 1
        return self.detector.detect(fs.images())

    def observe(self, rec) -> None:
        """Every frame set is a full one: nothing to learn from the last."""


def build_detector(cfg: ApplianceConfig, clip: Clip | None = None, rig: Rig | None = None):
    """The detect stage: oracle, the model on every frame set, or tracker-guided (``rig``: the
    calibration the reconstruction uses, default the config's)."""
    if cfg.detector.type == "oracle":
        if clip is None:
            raise ConfigError("detector.type = \"oracle\" needs source.type = \"fake\" (it reads the "
                              "simulator's ground truth)")
        return OracleStage(clip, bounce=cfg.source.fake.replay == "bounce")
    from .detect import Detector

    det = Detector.from_config(cfg.detector, cfg.resolve, frame_hw=_frame_hw(cfg))
    if cfg.detector.full_every > 1:
        return guided_stage(cfg, det, rig or build_rig(cfg))
    return ModelStage(det)


def guided_stage(cfg: ApplianceConfig, det, rig: Rig):
    """The tracker-guided detect stage over ``det`` as the config sets it (detector.full_every > 1)."""
    from .guided import GuidedStage

    return GuidedStage(det, rig, cfg.detector.full_every, cfg.reconstruct.min_views,
                       staggered=cfg.detector.staggered, max_windows=cfg.detector.max_windows,
                       pose_every=cfg.detector.pose_every, defer_full=cfg.detector.defer_full)


def _frame_hw(cfg: ApplianceConfig) -> tuple[int, int]:
    if cfg.source.type == "fake":
        return (cfg.sim.height, cfg.sim.width)
    v = getattr(cfg.source, "v4l2", None)
    return (v.height, v.width) if v is not None else (480, 640)
