"""Builds the parts a config describes: the rig, the camera source, the detector, the box a
viewpoint may look from."""
from __future__ import annotations

import numpy as np

from appliance.config import ApplianceConfig
from appliance.detect.guided import GuidedStage
from appliance.detect.model import Detector
from appliance.detect.stage import DetectStage, ModelStage
from appliance.errors import CalibrationError, ConfigError
from appliance.geometry.rig import Rig, load_rig
from appliance.sim.clip import Clip, render_clip
from appliance.sim.oracle import OracleStage
from appliance.sim.rigs import sim_rig


def build_rig(cfg: ApplianceConfig) -> Rig:
    """The calibration file if the config names one, else the simulator's exact rig."""
    if cfg.calibration.file:
        return load_rig(cfg.resolve(cfg.calibration.file))
    return sim_rig(cfg.sim.arrays, cfg.sim.width, cfg.sim.height, cfg.sim.fov_deg)


def build_source(cfg: ApplianceConfig, clip: Clip | None = None, realtime: bool = True, strict: bool = False):
    """The camera source of the config (drivers/), and the clip for the fake one. strict: every
    V4L2 camera must be there at open (see build_v4l2)."""
    kind = cfg.source.type
    if kind == "fake":
        from drivers.fake import FakeTrocarArray

        clip = clip or render_clip(cfg)
        f = cfg.source.fake
        src = FakeTrocarArray(clip.cameras, clip.jpegs, fps=f.fps, synced=f.synced,
                              clock_offset_ns={k: int(v * 1e6) for k, v in f.clock_offset_ms.items()},
                              jitter_ns=int(f.jitter_ms * 1e6), drop_rate=f.drop_rate, seed=f.seed,
                              realtime=realtime, size=(cfg.sim.width, cfg.sim.height),
                              bounce=f.replay == "bounce",
                              stalled_file=cfg.resolve(f.stalled_file) if f.stalled_file else "")
        return src, clip
    if kind == "replay":
        from drivers.replay import ReplaySource

        if not cfg.source.replay.path:
            raise ConfigError("source.replay.path: empty; set it to a folder written by `appliance record`")
        r = cfg.source.replay
        # Replayed in real time, the recorded capture times (another boot's monotonic clock) are
        # moved onto this clock, so latency and acquire time read true; as fast as it decodes
        # (dataset mine), they stay the recording's.
        live = r.realtime and realtime
        return ReplaySource(cfg.resolve(r.path), realtime=live, loop=r.loop, rebase=live), None
    if kind == "v4l2":
        return build_v4l2(cfg, strict), None
    raise ConfigError(f"source.type: {kind!r} not supported")


def build_v4l2(cfg: ApplianceConfig, strict: bool = False):
    """The V4L2 array. Each camera named by serial or USB port is looked up in sysfs on every
    (re)open, so it is found under whatever /dev/videoN it comes back as. strict: every camera
    must be there at open() (`appliance record`); otherwise the missing ones are reported and
    retried with back-off while the others run (the daemon must outlive an unplugged camera)."""
    from functools import partial

    from drivers import sysfs
    from drivers.source import SourceError
    from drivers.v4l2 import V4L2Camera, V4L2Source

    v = cfg.source.v4l2
    if not v.cameras:
        raise ConfigError("source.v4l2.cameras: empty; list each camera with a name and its serial "
                          "or USB port (see `appliance doctor`, which lists what is plugged in)")
    wanted = {c.name: f"serial={c.serial}" if c.serial else f"port={c.port}"
              for c in v.cameras if not c.device}
    try:
        for spec in wanted.values():
            sysfs.parse_identity(spec)
    except SourceError as exc:
        raise ConfigError(f"source.v4l2.cameras: {exc}") from None
    # Two slots with one identity is a config error, whatever is plugged in now.
    seen: dict[str, str] = {}
    for name, spec in wanted.items():
        if spec in seen:
            raise ConfigError(f"source.v4l2.cameras: {name} and {seen[spec]} both have {spec}; give each "
                              f"camera its own serial, or port= where serials repeat")
        seen[spec] = name
    cams = []
    for c in v.cameras:
        locate = None if c.device else partial(sysfs.locate, wanted[c.name], root=v.sysfs_root, slot=c.name)
        cams.append(V4L2Camera(c.name, c.device or wanted[c.name], width=v.width, height=v.height, fps=v.fps,
                               fourcc=v.fourcc, exposure_us=v.exposure, gain=v.gain, serial=c.serial,
                               locate=locate, backend=v.backend))
    sync, trigger = build_sync(cfg)
    return V4L2Source(cams, sync=sync, trigger=trigger, require_all=strict, wait_for_cameras=not strict,
                      backoff_max_s=v.reopen_max_s)


def sync_tolerance_ns(cfg: ApplianceConfig, fps: float) -> int:
    """The sync tolerance the live stats and doctor compare skew with: source.v4l2's for USB
    cameras; half a frame period for the simulated array and recordings."""
    if cfg.source.type == "v4l2":
        return int(cfg.source.v4l2.sync_tolerance_ms * 1e6)
    return int(0.5e9 / max(fps, 1e-3))


def build_sync(cfg: ApplianceConfig):
    """(synchroniser, trigger) of source.v4l2: software, by the buffer timestamps within the
    tolerance, no trigger; hardware, by the driver's frame sequence under the trigger of every
    array in source.v4l2.arrays (a ConfigError when none is listed), a frame further than the
    tolerance from its set taken out, a camera that missed a pulse renumbered."""
    from drivers.source import SourceError
    from drivers.sync import HardwareSync, SoftwareSync

    v = cfg.source.v4l2
    names = [c.name for c in v.cameras]
    tol = int(v.sync_tolerance_ms * 1e6)
    if v.sync == "software":
        return SoftwareSync(names, tol), None
    if not v.arrays:
        raise ConfigError("source.v4l2.sync = \"hardware\" needs the trocar arrays' USB devices: add a "
                          "[[source.v4l2.arrays]] per array (name, vid, pid, serial; `appliance doctor` "
                          "checks them), or set sync = \"software\"")
    from drivers.usb import ArraySpec, ArrayTriggers

    period = int(1e9 / v.fps)
    if tol * 2 >= period:
        raise ConfigError(f"source.v4l2.sync_tolerance_ms = {v.sync_tolerance_ms:g}: with the trigger it must be "
                          f"under half the frame period ({period / 2e6:.1f} ms at {v.fps:g} fps), or a frame "
                          f"a pulse late would pass as on time")
    try:
        trigger = ArrayTriggers([ArraySpec(a.name, f"{a.vid:04x}:{a.pid:04x}", a.serial) for a in v.arrays],
                                rate_hz=v.fps)
    except SourceError as exc:
        raise ConfigError(f"source.v4l2: {exc}") from None
    return HardwareSync(names, tolerance_ns=tol, period_ns=period,
                        max_wait_ns=max(200_000_000, 3 * period)), trigger


def check_rig(cfg: ApplianceConfig, rig: Rig, cameras: list[str]) -> None:
    """CalibrationError unless the rig names the source's cameras in the source's order: view v of a
    frame set is triangulated through the rig's camera v, so any other rig gives wrong 3D, silently."""
    if rig.names == list(cameras):
        return
    where = (f"calibration file {cfg.resolve(cfg.calibration.file)}" if cfg.calibration.file
             else "the simulator's rig (calibration.file is empty)")
    source = f"the source (source.type = \"{cfg.source.type}\")"
    if sorted(rig.names) == sorted(cameras):
        raise CalibrationError(f"{where} lists the cameras as {', '.join(rig.names)}; {source} delivers them as "
                               f"{', '.join(cameras)}. List the cameras in the config in the rig's order")
    fix = ("rename the cameras in [[source.v4l2.cameras]] to the rig's names, or calibrate these cameras "
           "with `appliance calibrate`" if cfg.source.type == "v4l2" else
           "set calibration.file to the calibration these cameras were taken with (a recorded session "
           "carries its own), or calibrate them with `appliance calibrate`")
    raise CalibrationError(f"{where} names the cameras {', '.join(rig.names)}; {source} has "
                           f"{', '.join(cameras)}. The 3D would be wrong: {fix}")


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
        return GuidedStage.from_config(cfg.detector, det, rig or build_rig(cfg), cfg.reconstruct.min_views,
                                       cfg.reconstruct.confirm_sets)
    return ModelStage(det)


def _frame_hw(cfg: ApplianceConfig) -> tuple[int, int]:
    if cfg.source.type == "fake":
        return (cfg.sim.height, cfg.sim.width)
    v = getattr(cfg.source, "v4l2", None)
    return (v.height, v.width) if v is not None else (480, 640)


def viewpoint_bounds(cfg: ApplianceConfig, rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """((3,) low, (3,) high) mm: the box a display's viewpoint may look from and at.

    The corners of the cameras' centres, the trocar ports, the configured viewpoints and the
    rig frame's origin, widened by ``render.viewpoint_margin_mm`` on every side.
    """
    points = [np.zeros((1, 3)), rig.centers.reshape(-1, 3)]
    points += [np.asarray(cfg.reconstruct.ports, float).reshape(-1, 3)]
    points += [np.array([vp.eye, vp.target], float) for vp in cfg.render.viewpoints]
    pts = np.concatenate(points)
    pts = pts[np.isfinite(pts).all(axis=1)]
    margin = cfg.render.viewpoint_margin_mm
    return pts.min(axis=0) - margin, pts.max(axis=0) + margin
