"""Builds the parts a config describes: the rig, the camera source, the detector."""
from __future__ import annotations

from appliance.config import ApplianceConfig
from appliance.detect.guided import GuidedStage
from appliance.detect.model import Detector
from appliance.detect.stage import DetectStage, ModelStage
from appliance.errors import ConfigError
from appliance.geometry.rig import Rig, load_rig
from appliance.sim.clip import Clip, render_clip
from appliance.sim.oracle import OracleStage
from appliance.sim.rigs import sim_rig


def build_rig(cfg: ApplianceConfig) -> Rig:
    """The calibration file if the config names one, else the simulator's exact rig."""
    if cfg.calibration.file:
        return load_rig(cfg.resolve(cfg.calibration.file))
    return sim_rig(cfg.sim.arrays, cfg.sim.width, cfg.sim.height, cfg.sim.fov_deg)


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


def build_detector(cfg: ApplianceConfig, clip: Clip | None = None, rig: Rig | None = None) -> DetectStage:
    """The detect stage: oracle, the model on every frame set, or tracker-guided (``rig``: the
    calibration the reconstruction uses, default the config's)."""
    if cfg.detector.type == "oracle":
        if clip is None:
            raise ConfigError("detector.type = \"oracle\" needs source.type = \"fake\" (it reads the "
                              "simulator's ground truth)")
        return OracleStage(clip, bounce=cfg.source.fake.replay == "bounce")
    det = Detector.from_config(cfg.detector, cfg.resolve, frame_hw=_frame_hw(cfg))
    if cfg.detector.full_every > 1:
        return GuidedStage.from_config(cfg.detector, det, rig or build_rig(cfg), cfg.reconstruct.min_views)
    return ModelStage(det)


def _frame_hw(cfg: ApplianceConfig) -> tuple[int, int]:
    if cfg.source.type == "fake":
        return (cfg.sim.height, cfg.sim.width)
    v = getattr(cfg.source, "v4l2", None)
    return (v.height, v.width) if v is not None else (480, 640)
