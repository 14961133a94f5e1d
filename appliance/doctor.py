"""`appliance doctor`: checks a box end to end and says, per check, what to fix.

Every check gives ``pass``, ``warn`` or ``fail`` (``skip`` when a check it
needs failed first: it changes nothing), a one-line detail and a one-line fix.
Exit code: 0 all pass, 1 some warning, 2 some failure. The checks follow the
data: cameras -> frames -> exposure -> sync -> calibration -> model -> EGL ->
Zenoh -> disk, so the three ways a box goes dark stay apart:

- no cameras:               ``cameras`` fails ("no cameras found");
- cameras but no frames:    ``cameras`` passes, ``frames`` fails;
- frames but a bad rig:     the camera lines pass, a ``calibration*`` line fails.

``diagnose(cfg)`` returns the checks; the command prints them as a table or,
with ``--json``, as a list of ``{check, status, detail, fix, data}``.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import ApplianceConfig, load_config
from .errors import ApplianceError

PASS, WARN, FAIL, SKIP = "pass", "warn", "fail", "skip"
EXIT_CODES = {PASS: 0, SKIP: 0, WARN: 1, FAIL: 2}

BLACK, SATURATED = 15.0, 240.0          # mean grey level 0-255
RATE_WARN, RATE_FAIL = 0.9, 0.5         # measured / nominal frame rate
BPE_WARN_PX, BPE_FAIL_PX = 3.0, 8.0
DISK_WARN_BYTES, DISK_FAIL_BYTES = 5e9, 1e9
DISPLAY_WAIT_S = 1.0                    # for a display's liveliness token to arrive
BPE_SETS = 5                            # frame sets the detector and reconstruction run on
SPEED_RUNS = 3


@dataclass
class Check:
    """One line of the report."""

    name: str
    status: str
    detail: str
    fix: str = ""
    data: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        # driver errors list one camera a line; a report line stays one line
        self.detail = "; ".join(p.strip() for p in self.detail.splitlines() if p.strip())

    def as_dict(self) -> dict:
        return {"check": self.name, "status": self.status, "detail": self.detail, "fix": self.fix,
                "data": self.data}


@dataclass
class Capture:
    """What reading the source gave. stamps: per frame set, capture_ns per view (None = missing)."""

    cameras: list                   # drivers.source.CameraInfo
    stamps: list[list[int | None]] = field(default_factory=list)
    skews: list[tuple[int, ...]] = field(default_factory=list)
    samples: list = field(default_factory=list)    # a few whole FrameSets, images included
    empty: int = 0                  # reads that gave no frame at all
    waited_s: float = 0.0
    error: str = ""


def exit_code(checks: list[Check]) -> int:
    return max((EXIT_CODES[c.status] for c in checks), default=0)


def recording_dir() -> Path:
    """Where `appliance record` and the service keep sessions: $STATE_DIRECTORY or ~/.local/share/easyvis."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) if state else Path.home() / ".local" / "share" / "easyvis"


# ---------------------------------------------------------------- cameras

def _cameras(cfg: ApplianceConfig, source, clip, frames: int):
    """(checks, source or None, clip): are the cameras there and mapped to their slots."""
    from drivers.source import SourceError

    from .runtime import build_source

    kind = cfg.source.type
    checks: list[Check] = []
    try:
        if source is None and kind == "v4l2":
            checks += _v4l2_slots(cfg)
            if checks[-1].status == FAIL:
                return checks, None, clip
        if source is None and kind == "fake":
            from .runtime import render_clip

            # only the frame sets read: a cold start renders seconds, not the whole loop
            n = min(frames, cfg.source.fake.clip_frames)
            clip = clip or render_clip(cfg, frames=n, progress=lambda m: print(f"doctor: {m}", file=sys.stderr))
        if source is None:
            source, clip = build_source(cfg, clip)
            if kind == "v4l2":
                source.require_all = False   # open what there is, so each camera is reported
    except (ApplianceError, SourceError) as exc:
        fix = ("record a session with `appliance record --out DIR` and set source.replay.path to it"
               if kind == "replay" else "fix the [source] section of the config")
        return checks + [Check("cameras", FAIL, str(exc), fix)], None, clip
    infos = list(source.describe())
    if not infos:
        return checks + [Check("cameras", FAIL, "no cameras found",
                               "check the USB cable and the udev rules (ls -l /dev/easyvis)")], None, clip
    names = ", ".join(c.name for c in infos)
    size = (f"{infos[0].width}x{infos[0].height} at " if infos[0].width else "") + f"{infos[0].fps:.1f} fps"
    if kind == "v4l2" and checks:
        checks[-1].data["cameras"] = [c.name for c in infos]
        return checks, source, clip
    if kind == "replay" and hasattr(source, "recording"):
        rec = source.recording
        detail = (f"{len(infos)} cameras in recording {rec.directory} ({rec.kind}, "
                  f"{len(rec.sets)} frame sets): {names}, {size}")
        if rec.kind == "easyvis" and not rec.meta.get("complete", True):
            return checks + [Check("cameras", WARN, detail + "; the recording was cut short",
                                   "record it again (the recorder did not close it)")], source, clip
    elif kind == "fake":
        detail = f"{len(infos)} simulated cameras (fake trocar array): {names}, {size}"
    else:
        detail = f"{len(infos)} cameras: {names}, {size}"
    return checks + [Check("cameras", PASS, detail, data={"cameras": [c.name for c in infos]})], source, clip


def _v4l2_slots(cfg: ApplianceConfig) -> list[Check]:
    """V4L2 devices in sysfs, each config slot matched by serial / port (and the USB arrays)."""
    from drivers import sysfs

    v = cfg.source.v4l2
    devices = sysfs.list_video_devices(root=v.sysfs_root)
    seen = ", ".join(d.describe() for d in devices) or "none"
    explicit = [c for c in v.cameras if c.device]
    if not devices and not any(os.path.exists(c.device) for c in explicit):
        return [Check("cameras", FAIL, "no cameras found",
                      "check the USB cable and the udev rules (ls -l /dev/easyvis /dev/video*; "
                      "udevadm info /dev/videoN)",
                      {"sysfs": str(Path(v.sysfs_root) / "class" / "video4linux")})]
    if not v.cameras:
        return [Check("cameras", FAIL, f"source.v4l2.cameras is empty; plugged in: {seen}",
                      "add a [[source.v4l2.cameras]] with name and serial (or port) per camera")]
    wanted = {c.name: (f"serial={c.serial}" if c.serial else f"port={c.port}")
              for c in v.cameras if not c.device}
    try:
        slots, problems = sysfs.match_slots(devices, {"array": wanted})
    except Exception as exc:   # a malformed identity in the config
        return [Check("cameras", FAIL, str(exc), "fix the serial / port of that camera in the config")]
    problems += [f"array/{c.name}: {c.device} does not exist" for c in explicit
                 if not os.path.exists(c.device)]
    checks = []
    for a in v.arrays:
        checks.append(_usb_array(a, v.sync == "hardware"))
    if problems:
        return checks + [Check("cameras", FAIL,
                               f"{len(problems)} of {len(v.cameras)} camera slots unmapped: "
                               + "; ".join(problems),
                               "plug the camera in or fix its serial / port in the config "
                               "(`appliance doctor` lists what is plugged in)", {"found": seen})]
    mapped = ", ".join(f"{c.name}={c.device or slots['array'][c.name].describe()}" for c in v.cameras)
    return checks + [Check("cameras", PASS, f"{len(v.cameras)} cameras mapped: {mapped}")]


def _usb_array(array, needed: bool) -> Check:
    """The array's own USB device (VID:PID, serial): the hardware trigger talks to it."""
    from drivers.source import SourceError

    name, usb_id = f"usb.{array.name}", f"{array.vid:04x}:{array.pid:04x}"
    fix = ("check the array's USB cable and its vid / pid / serial in the config (the hardware trigger "
           "needs it)" if needed else "needed only for the hardware trigger; check the cable")
    try:
        from drivers.usb import find_array

        _, info = find_array(usb_id, array.serial)
    except ImportError as exc:
        return Check(name, FAIL if needed else WARN, f"pyusb is not installed ({exc})", "pip install pyusb")
    except SourceError as exc:
        return Check(name, FAIL if needed else WARN, str(exc), fix)
    return Check(name, PASS, f"trocar array {usb_id} at port {info.port}, serial {info.serial or '(unreadable)'}")


# ---------------------------------------------------------------- frames

def _read_timeout_s(n: int, fps: float) -> float:
    return 1.0 + 1.5 * n / max(fps, 1.0)


def _capture(source, frames: int) -> Capture:
    """Read up to `frames` frame sets (within a deadline); keep stamps of all, images of a few."""
    from drivers.source import SourceError

    infos = list(source.describe())
    cap = Capture(infos)
    fps = min(c.fps for c in infos) or 30.0
    limit_s = _read_timeout_s(frames, fps)
    every = max(1, frames // BPE_SETS)
    t0 = time.monotonic()
    try:
        source.open()
    except SourceError as exc:
        cap.error = str(exc)
        return cap
    cap.cameras = list(source.describe())    # a replay knows its sizes once its videos are open
    try:
        while len(cap.stamps) < frames:
            left = limit_s - (time.monotonic() - t0)
            if left <= 0:
                break
            fs = source.read(timeout_s=min(0.5, left))
            if fs is None:
                if getattr(source, "finished", False):
                    break
                cap.empty += 1
                continue
            if all(f is None for f in fs.frames):
                cap.empty += 1
                continue
            if len(cap.stamps) % every == 0 and len(cap.samples) < BPE_SETS:
                cap.samples.append(fs)
            cap.stamps.append([None if f is None else f.capture_ns for f in fs.frames])
            cap.skews.append(fs.skew_ns)
    except SourceError as exc:
        cap.error = str(exc)
    finally:
        cap.waited_s = max(time.monotonic() - t0, limit_s if not cap.stamps else 0.0)
        source.close()
    return cap


def _frames(cap: Capture) -> Check:
    names = [c.name for c in cap.cameras]
    if not cap.stamps:
        if cap.error:
            return Check("frames", FAIL, f"cameras found but they do not stream: {cap.error}",
                         "check permissions and modes with `v4l2-ctl -d DEV --all`, then replug")
        return Check("frames", FAIL, f"cameras found but no frames within {cap.waited_s:.1f} s",
                     "check exposure/trigger/bandwidth (`v4l2-ctl -d DEV --all`; MJPG, a lower fps, "
                     "or one array per USB controller)")
    t = np.array([[np.nan if s is None else s for s in row] for row in cap.stamps], float)   # (S, V)
    rates, missing, silent = {}, {}, []
    for v, info in enumerate(cap.cameras):
        col = t[:, v][np.isfinite(t[:, v])]
        missing[info.name] = float(1 - len(col) / len(t))
        if len(col) == 0:
            silent.append(info.name)
        elif len(col) >= 2 and col[-1] > col[0]:
            rates[info.name] = (len(col) - 1) / ((col[-1] - col[0]) / 1e9)
    data = {"sets": len(t), "fps": {k: round(r, 2) for k, r in rates.items()},
            "nominal_fps": {c.name: c.fps for c in cap.cameras}, "missing": missing}
    if silent:
        return Check("frames", FAIL, f"no frames from {', '.join(silent)} in {len(t)} frame sets "
                     f"(the other cameras deliver)",
                     "check that camera's cable and exposure (`appliance record` a few seconds to see it)",
                     data)
    if not rates:
        return Check("frames", WARN, f"only {len(t)} frame set(s) read: rate not measurable",
                     "run again with more --frames", data)
    ratio = {c.name: rates.get(c.name, 0.0) / c.fps for c in cap.cameras if c.fps}
    worst = min(ratio, key=ratio.get) if ratio else names[0]
    lo, hi = min(rates.values()), max(rates.values())
    nominal = max(c.fps for c in cap.cameras)
    gaps = max(missing.values())
    detail = (f"{len(names)} cameras at {lo:.1f}" + (f"-{hi:.1f}" if hi - lo >= 0.05 else "")
              + f" fps (nominal {nominal:.1f}) over {len(t)} frame sets, views missing "
              f"{gaps:.0%} at worst")
    r = ratio.get(worst, 1.0)
    if r < RATE_WARN:
        return Check("frames", FAIL if r < RATE_FAIL else WARN,
                     detail + f"; {worst} delivers {rates.get(worst, 0):.1f} fps",
                     "USB bandwidth or exposure too long: use MJPG, a lower fps or shorter exposure, "
                     "or spread the arrays over USB controllers", data)
    if gaps > 1 - RATE_WARN:
        return Check("frames", WARN, detail, "a camera drops views: check its cable and the USB bus load",
                     data)
    return Check("frames", PASS, detail, data=data)


def _exposure(cap: Capture) -> Check:
    import cv2

    means: dict[str, list[float]] = {c.name: [] for c in cap.cameras}
    for fs in cap.samples:
        for f in fs.frames:
            if f is not None:
                means[f.camera].append(float(cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY).mean()))
    level = {k: float(np.mean(v)) for k, v in means.items() if v}
    if not level:
        return Check("exposure", SKIP, "no frames to look at")
    black = [f"{k} ({v:.0f})" for k, v in level.items() if v < BLACK]
    bright = [f"{k} ({v:.0f})" for k, v in level.items() if v > SATURATED]
    data = {"mean": {k: round(v, 1) for k, v in level.items()}}
    if black:
        return Check("exposure", FAIL, f"black image from {', '.join(black)} (mean grey < {BLACK:g})",
                     "check the box light and the lens; raise source.v4l2.exposure / gain", data)
    if bright:
        return Check("exposure", FAIL, f"saturated image from {', '.join(bright)} "
                     f"(mean grey > {SATURATED:g})", "lower source.v4l2.exposure / gain or the light", data)
    return Check("exposure", PASS, f"mean grey {min(level.values()):.0f}-{max(level.values()):.0f} "
                 f"of 255", data=data)


def _sync(cap: Capture, cfg: ApplianceConfig) -> Check:
    fps = min(c.fps for c in cap.cameras) or 30.0
    tol_ms = cfg.source.v4l2.sync_tolerance_ms if cfg.source.type == "v4l2" else 500.0 / fps
    if len(cap.cameras) < 2:
        return Check("sync", PASS, "one camera: nothing to synchronise")
    per: dict[str, list[int]] = {c.name: [] for c in cap.cameras}
    for row, skew in zip(cap.stamps, cap.skews):
        if sum(s is not None for s in row) >= 2:
            for info, s, k in zip(cap.cameras, row, skew):
                if s is not None:
                    per[info.name].append(abs(int(k)))
    per = {k: v for k, v in per.items() if v}
    if not per:
        return Check("sync", SKIP, "no frame set with two views")
    med = {k: float(np.median(v)) / 1e6 for k, v in per.items()}
    p95 = float(np.percentile(np.concatenate([np.asarray(v) for v in per.values()]), 95)) / 1e6
    worst = max(med, key=med.get)
    data = {"median_ms": {k: round(v, 3) for k, v in med.items()}, "p95_ms": round(p95, 3),
            "tolerance_ms": tol_ms}
    detail = f"skew median {med[worst]:.2f} ms at worst ({worst}), p95 {p95:.2f} ms (tolerance {tol_ms:.1f} ms)"
    fix = ("hardware sync: check the trigger cable; software sync: cameras free-run, so lower the USB "
           "load or raise source.v4l2.sync_tolerance_ms")
    if med[worst] > tol_ms:
        return Check("sync", FAIL, detail, fix, data)
    if p95 > tol_ms:
        return Check("sync", WARN, detail, fix, data)
    return Check("sync", PASS, detail, data=data)


# ---------------------------------------------------------------- calibration

def _calibration(cfg: ApplianceConfig, infos: list, cap: Capture | None):
    """(checks, rig or None): present, matching the cameras, its age."""
    from .errors import CalibrationError
    from .rig import load_rig
    from .runtime import build_rig

    file = cfg.calibration.file
    recal = "run `appliance calibrate` and point calibration.file at the rig TOML"
    if not file and cfg.source.type == "v4l2":
        return [Check("calibration", FAIL, "calibration.file is empty: the simulator's rig does not "
                      "describe real cameras", recal),
                Check("calibration.age", SKIP, "no calibration")], None
    path = cfg.resolve(file) if file else None
    try:
        rig = load_rig(path) if path else build_rig(cfg)
    except CalibrationError as exc:
        return [Check("calibration", FAIL, str(exc), recal),
                Check("calibration.age", SKIP, "no calibration")], None
    where = str(path) if path else "the simulator's exact rig (calibration.file empty)"
    checks = []
    names = [c.name for c in infos]
    sizes = {c.name: (c.width, c.height) for c in infos}
    for fs in (cap.samples if cap else []):     # what the frames really are beats what the source says
        for f in fs.frames:
            if f is not None:
                sizes[f.camera] = (f.image.shape[1], f.image.shape[0])
    data = {"file": str(path) if path else "", "cameras": rig.names}
    if not infos:
        checks.append(Check("calibration", WARN, f"{where}: {len(rig)} cameras; no cameras to compare",
                            "fix the cameras first", data))
    elif set(rig.names) != set(names):
        checks.append(Check("calibration", FAIL, f"{where} has cameras {rig.names}, the source has {names}",
                            "calibrate these cameras with `appliance calibrate`, or name the cameras in "
                            "the config as in the rig", data))
    elif rig.names != names:
        checks.append(Check("calibration", FAIL, f"{where} lists the cameras in another order "
                            f"({rig.names}) than the source ({names})",
                            "list the cameras in the config in the rig's order", data))
    else:
        wrong = [f"{n} is {sizes[n][0]}x{sizes[n][1]}, calibrated at {rig[n].size[0]}x{rig[n].size[1]}"
                 for n in names if tuple(sizes[n]) != tuple(rig[n].size)]
        if wrong:
            checks.append(Check("calibration", FAIL, f"{where}: " + "; ".join(wrong),
                                "set the capture size to the calibrated one, or calibrate at this size",
                                data))
        else:
            checks.append(Check("calibration", PASS, f"{where}: {len(rig)} cameras match "
                                f"({names[0]}...{names[-1]}, {sizes[names[0]][0]}x{sizes[names[0]][1]})",
                                data=data))
    checks.append(_age(cfg, path))
    return checks, (rig if checks[0].status == PASS else None)


def _age(cfg: ApplianceConfig, path: Path | None) -> Check:
    if path is None:
        return Check("calibration.age", PASS, "the simulator's rig does not age")
    days = (time.time() - path.stat().st_mtime) / 86400
    limit = cfg.calibration.max_age_days
    data = {"days": round(days, 1), "max_age_days": limit}
    if days > limit:
        return Check("calibration.age", WARN, f"calibrated {days:.0f} days ago (file date), more than "
                     f"calibration.max_age_days = {limit:g}",
                     "recalibrate with `appliance calibrate` (or check it: the BPE line)", data)
    return Check("calibration.age", PASS, f"{days:.0f} days old (limit {limit:g})", data=data)


def _bpe(cfg: ApplianceConfig, rig, stage, note: str, cap: Capture | None) -> Check:
    """The reprojection error of the current detections: a moved camera shows up here.

    Measured with every associated view kept (no rejection, a wide association
    gate): the pipeline's robust triangulation drops a view that disagrees by
    more than reject_threshold_px, which hides a drifted rig behind a low BPE
    and objects split in two. The pipeline's own figure is in the detail.
    """
    from .reconstruct import Reconstructor

    if rig is None:
        return Check("calibration.bpe", SKIP, "no usable calibration")
    if stage is None:
        return Check("calibration.bpe", SKIP, f"no detector: {note}")
    if cap is None or not cap.samples:
        return Check("calibration.bpe", SKIP, "no frames")
    r = cfg.reconstruct
    strict = Reconstructor(rig, reject_threshold_px=1e6, min_views=r.min_views,
                           association_threshold_px=4 * r.association_threshold_px,
                           kpt_conf_threshold=cfg.detector.kpt_conf_threshold)
    live = Reconstructor(rig, r.reject_threshold_px, r.min_views, r.association_threshold_px,
                         cfg.detector.kpt_conf_threshold)
    total = n = live_total = live_n = detections = 0
    for fs in cap.samples:
        dets = stage.detect_frameset(fs)
        detections += sum(len(d or []) for d in dets)
        a, b = strict(dets), live(dets)
        if a.bpe_count:
            total, n = total + a.bpe_px * a.bpe_count, n + a.bpe_count
        if b.bpe_count:
            live_total, live_n = live_total + b.bpe_px * b.bpe_count, live_n + b.bpe_count
    by = f" ({note})" if note else ""
    if not n:
        return Check("calibration.bpe", WARN, f"nothing reconstructed in {len(cap.samples)} frame sets "
                     f"({detections} detections){by}",
                     "put a grasper or beans where two cameras see them and run again")
    bpe = total / n
    data = {"bpe_px": round(bpe, 3), "observations": n,
            "pipeline_bpe_px": round(live_total / live_n, 3) if live_n else None}
    detail = (f"{bpe:.1f} px reprojection error over {n} observations in {len(cap.samples)} frame sets"
              f"{by}; the pipeline, dropping views over {r.reject_threshold_px:g} px, would report "
              f"{live_total / live_n if live_n else float('nan'):.1f} px")
    if bpe > BPE_FAIL_PX:
        return Check("calibration.bpe", FAIL, f"drifted rig: {detail}",
                     "recalibrate with `appliance calibrate` (a camera moved since calibration)", data)
    if bpe > BPE_WARN_PX:
        return Check("calibration.bpe", WARN, detail,
                     "recalibrate soon with `appliance calibrate` (the rig is drifting)", data)
    return Check("calibration.bpe", PASS, detail, data=data)


# ---------------------------------------------------------------- model

def _model(cfg: ApplianceConfig, clip, cap: Capture | None):
    """(checks, detection stage or None, why there is none / which stage it is)."""
    from .runtime import ModelStage, OracleStage

    fake = cfg.source.type == "fake" and clip is not None
    if cfg.detector.type == "oracle":
        if not fake:
            return [Check("model", FAIL, 'detector.type = "oracle" needs source.type = "fake" (it reads '
                          "the simulator's ground truth)", 'set detector.type = "onnx"'),
                    Check("model.speed", SKIP, "no model")], None, "oracle needs the fake source"
        return [Check("model", PASS, "detector.type = oracle: the simulator's ground truth, no model"),
                Check("model.speed", SKIP, "no model (oracle)")], OracleStage(clip), "oracle"
    from .detect import Detector
    from .errors import ModelError

    try:
        det = Detector.from_config(cfg.detector, cfg.resolve)
    except ModelError as exc:
        why = str(exc)
    except Exception as exc:    # onnxruntime missing or broken
        why = f"{type(exc).__name__}: {exc}"
    else:
        stage = ModelStage(det)
        want = cfg.detector.providers[0]
        info = det.info
        detail = (f"{det.path.name}: {info.nc} classes ({', '.join(info.names[i] for i in sorted(info.names))}), "
                  f"{det.nk} keypoints, input {det.input_hw[0]}x{det.input_hw[1]}, {det.provider}")
        data = {"path": str(det.path), "provider": det.provider, "input_hw": list(det.input_hw)}
        if det.provider != want:
            model = Check("model", WARN, detail + f" (configured {want})",
                          f"install the runtime for {want} (onnxruntime-gpu, CUDA / TensorRT) or list "
                          f"CPUExecutionProvider first in detector.providers", data)
        else:
            model = Check("model", PASS, detail, data=data)
        return [model, _speed(cfg, stage, cap)], stage, ""
    fail = Check("model", FAIL, why, "set detector.model to an exported YOLOv8-Pose ONNX "
                 "(`appliance train --export FILE`)")
    if fake:
        return ([fail, Check("model.speed", SKIP, "no model")], OracleStage(clip),
                "oracle: the simulator's ground truth, as the model did not load")
    return [fail, Check("model.speed", SKIP, "no model")], None, "the model did not load"


def _speed(cfg: ApplianceConfig, stage, cap: Capture | None) -> Check:
    from drivers.sync import make_frameset
    from drivers.source import Frame

    if cap and cap.samples:
        fs = max(cap.samples, key=lambda s: sum(f is not None for f in s.frames))
    elif cap and cap.cameras:
        frames = [Frame(c.name, np.full((c.height, c.width, 3), 114, np.uint8), 0, 0) for c in cap.cameras]
        fs = make_frameset(0, [c.name for c in cap.cameras], frames)
    else:
        return Check("model.speed", SKIP, "no cameras to size the input")
    stage.detect_frameset(fs)           # the first run allocates; the pipeline warms up too
    times = []
    for _ in range(SPEED_RUNS):
        t0 = time.perf_counter()
        stage.detect_frameset(fs)
        times.append((time.perf_counter() - t0) * 1e3)
    ms, budget = float(np.median(times)), cfg.pipeline.budget_ms
    views = sum(f is not None for f in fs.frames)
    data = {"detect_ms": round(ms, 2), "budget_ms": budget}
    detail = f"detect {ms:.0f} ms for {views} views (pipeline.budget_ms {budget:g} a frame set)"
    if ms <= budget:
        return Check("model.speed", PASS, detail, data=data)
    return Check("model.speed", WARN if ms <= 2 * budget else FAIL, detail,
                 "use a GPU provider or a smaller model (appliance train --scale t --imgsz 320), "
                 "or raise pipeline.budget_ms", data)


# ---------------------------------------------------------------- EGL, Zenoh, disk

def _egl() -> Check:
    from .errors import RenderError
    from .gl import create_context

    try:
        ctx = create_context()
    except RenderError as exc:
        return Check("egl", FAIL, str(exc), "apt-get install libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri")
    try:
        renderer = ctx.info.get("GL_RENDERER", "?")
        version = ctx.version_code
    finally:
        ctx.release()
    return Check("egl", PASS, f"off-screen OpenGL {version // 100}.{version % 100 // 10} on {renderer}",
                 data={"renderer": renderer})


def _zenoh(cfg: ApplianceConfig) -> list[Check]:
    """The session opens on the configured endpoints; are displays subscribed?"""
    from .errors import ConfigError
    from .publish import Publisher

    z = cfg.zenoh
    where = f"{z.mode}, listen {list(z.listen) if z.mode == 'peer' else []}, connect {list(z.connect)}"
    try:
        pub = Publisher(z, cfg.box)
    except ConfigError as exc:
        if "already in use" in str(exc):
            return _zenoh_running(cfg, str(exc))
        return [Check("zenoh", FAIL, str(exc), "fix [zenoh] in the config"),
                Check("zenoh.displays", SKIP, "no session")]
    try:
        end = time.monotonic() + DISPLAY_WAIT_S
        while pub.displays() == 0 and time.monotonic() < end:
            time.sleep(0.02)
        n = pub.displays()
    finally:
        pub.close()
    return [Check("zenoh", PASS, f"session opens ({where})", data={"endpoints": list(z.listen)}),
            _displays(n)]


def _zenoh_running(cfg: ApplianceConfig, error: str) -> list[Check]:
    """The listen port is taken: if it is the appliance itself, ask it through a client session."""
    import zenoh

    from .config.models import Zenoh
    from .publish import zenoh_config

    z = cfg.zenoh
    base = f"{z.prefix}/{cfg.box}"
    connect = [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for ep in z.listen]
    try:
        conf = zenoh_config(Zenoh(mode="client", listen=[], connect=connect, prefix=z.prefix))
        # something that is not Zenoh would hold the handshake for the default 10 s
        conf.insert_json5("transport/unicast/open_timeout", "1000")
        s = zenoh.open(conf)
    except (ApplianceError, zenoh.ZError):
        s = None
    if s is not None:
        try:
            alive = [r for r in s.liveliness().get(f"{base}/alive", timeout=1.0) if r.ok]
            shown = [r for r in s.liveliness().get(f"{base}/display/*", timeout=1.0) if r.ok]
        finally:
            s.close()
        if alive:
            return [Check("zenoh", PASS, f"the running appliance ({base}) holds {', '.join(z.listen)}; "
                          f"checked through it"), _displays(len(shown))]
    return [Check("zenoh", FAIL, error, "stop the program that listens there (`ss -ltnp`) or choose "
                  "another port in zenoh.listen"),
            Check("zenoh.displays", SKIP, "no session")]


def _displays(n: int) -> Check:
    if n:
        return Check("zenoh.displays", PASS, f"{n} display(s) subscribed", data={"displays": n})
    return Check("zenoh.displays", WARN, "no display subscribed",
                 "start `appliance watch --connect <this box>` on the display PC, or check the network",
                 {"displays": 0})


def _disk() -> Check:
    d = recording_dir()
    probe = d
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    data = {"path": str(d), "free_bytes": free}
    detail = f"{free / 1e9:.1f} GB free for recordings in {d}"
    if probe == d and not os.access(d, os.W_OK | os.X_OK):
        return Check("disk", FAIL, f"{d} is not writable", "give the service user write access "
                     "(the unit's StateDirectory=)", data)
    if free < DISK_FAIL_BYTES or free < DISK_WARN_BYTES:
        return Check("disk", FAIL if free < DISK_FAIL_BYTES else WARN, detail,
                     f"delete old sessions from {d} or give it a bigger disk", data)
    return Check("disk", PASS, detail, data=data)


# ---------------------------------------------------------------- the whole run

def _crashed(name: str, exc: Exception) -> Check:
    return Check(name, FAIL, f"the check itself failed: {type(exc).__name__}: {exc}",
                 "report this with the output of `appliance doctor --json`")


def _guard(name: str, fn, *args):
    """Run one check; a check that crashes is a failure of that line, not a traceback."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - the doctor must finish its report
        return _crashed(name, exc)


def diagnose(cfg: ApplianceConfig, frames: int = 30, source=None, clip=None) -> list[Check]:
    """Every check, in order. source/clip: use these instead of building them from cfg (tests)."""
    try:
        checks, source, clip = _cameras(cfg, source, clip, frames)
    except Exception as exc:  # noqa: BLE001
        checks, source = [_crashed("cameras", exc)], None
    cap = _guard("frames", _capture, source, frames) if source is not None else None
    if isinstance(cap, Capture):
        checks.append(_guard("frames", _frames, cap))
        if cap.stamps:
            checks += [_guard("exposure", _exposure, cap), _guard("sync", _sync, cap, cfg)]
        else:
            checks += [Check("exposure", SKIP, "no frames"), Check("sync", SKIP, "no frames")]
    else:
        checks += [cap] if isinstance(cap, Check) else []
        cap = None
        why = "no cameras" if source is None else "no frames"
        checks += [Check(n, SKIP, why) for n in ("frames", "exposure", "sync")
                   if not any(c.name == n for c in checks)]
    infos = cap.cameras if cap else []
    try:
        cal, rig = _calibration(cfg, infos, cap)
    except Exception as exc:  # noqa: BLE001
        cal, rig = [_crashed("calibration", exc)], None
    try:
        model, stage, note = _model(cfg, clip, cap)
    except Exception as exc:  # noqa: BLE001
        model, stage, note = [_crashed("model", exc)], None, "the model check failed"
    checks += cal + [_guard("calibration.bpe", _bpe, cfg, rig, stage, note, cap)] + model
    checks.append(_guard("egl", _egl))
    zen = _guard("zenoh", _zenoh, cfg)
    checks += zen if isinstance(zen, list) else [zen]
    checks.append(_guard("disk", _disk))
    return checks


# ---------------------------------------------------------------- output

def format_table(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks) + 2
    lines = [f"{'CHECK':<{width}}{'STATUS':<8}DETAIL"]
    for c in checks:
        status = c.status if c.status in (PASS, SKIP) else c.status.upper()
        lines.append(f"{c.name:<{width}}{status:<8}{c.detail}")
        if c.fix and c.status in (WARN, FAIL):
            lines.append(f"{'':<{width + 8}}fix: {c.fix}")
    return "\n".join(lines)


def summary(checks: list[Check], seconds: float) -> str:
    counts = {s: sum(c.status == s for c in checks) for s in (PASS, WARN, FAIL, SKIP)}
    parts = [f"{counts[s]} {s}" for s in (PASS, WARN, FAIL, SKIP) if counts[s] or s == PASS]
    verdict = {0: "all good", 1: "works, with warnings", 2: "needs fixing"}[exit_code(checks)]
    return f"doctor: {', '.join(parts)} in {seconds:.1f} s: {verdict}"


def cmd_doctor(args) -> int:
    if args.frames < 2:
        raise ApplianceError(f"--frames {args.frames}: need at least 2 frame sets to measure a rate")
    cfg = load_config(args.config)
    t0 = time.monotonic()
    checks = diagnose(cfg, frames=args.frames)
    if args.json:
        print(json.dumps([c.as_dict() for c in checks], indent=2))
    else:
        print(format_table(checks))
        print(summary(checks, time.monotonic() - t0))
    return exit_code(checks)


def register(sub) -> None:
    help_ = ("check cameras, calibration, model, EGL, Zenoh and disk; a table with a fix per line "
             "(exit 0 all pass, 1 warnings, 2 failures)")
    p = sub.add_parser("doctor", help=help_, description=help_)
    p.add_argument("--config", "-c", help="appliance config TOML (default config/box-5cam.toml)")
    p.add_argument("--json", action="store_true", help="print the checks as a JSON list")
    p.add_argument("--frames", type=int, default=30, help="frame sets to read from the cameras (default 30)")
    p.set_defaults(func=cmd_doctor)
