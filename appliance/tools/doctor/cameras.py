"""The camera checks: are the cameras there and mapped to their config slots (V4L2 devices in
sysfs, the arrays' own USB devices), do they stream frames at their nominal rate, is the image
neither black nor saturated, and are the views of a frame set taken together (sync skew).
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from appliance.config import ApplianceConfig
from appliance.errors import ApplianceError
from appliance.tools.doctor.checks import (BLACK, BPE_SETS, FAIL, PASS, RATE_FAIL, RATE_WARN, RUN_SETS, SATURATED, SKIP, WARN,
                     Capture, Check)


def _cameras(cfg: ApplianceConfig, source, clip, frames: int):
    """(checks, source or None, clip): are the cameras there and mapped to their slots."""
    from drivers.source import SourceError

    from appliance.pipeline.build import build_source

    kind = cfg.source.type
    checks: list[Check] = []
    try:
        if source is None and kind == "v4l2":
            checks += _v4l2_slots(cfg)
            if checks[-1].status == FAIL:
                return checks, None, clip
        if source is None and kind == "fake":
            from appliance.sim.clip import render_clip

            # only the frame sets read: a cold start renders seconds, not the whole loop
            n = min(frames, cfg.source.fake.clip_frames)
            clip = clip or render_clip(cfg, frames=n, progress=lambda m: print(f"doctor: {m}", file=sys.stderr))
        if source is None:
            source, clip = build_source(cfg, clip)
            if kind == "v4l2":
                source.require_all = False   # open what there is, so each camera is reported
                source.wait_for_cameras = False  # ... and with none there, say so now (the daemon waits)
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
            if len(cap.run) < RUN_SETS:
                cap.run.append(fs)
            cap.stamps.append([None if f is None else f.capture_ns for f in fs.frames])
            cap.skews.append(fs.skew_ns)
            cap.timing.append(_timing_only(fs))
    except SourceError as exc:
        cap.error = str(exc)
    finally:
        cap.waited_s = max(time.monotonic() - t0, limit_s if not cap.stamps else 0.0)
        source.close()
    counts = getattr(source, "sync_counts", None)     # optional in the source protocol
    cap.counts = counts() if counts is not None else {}
    return cap


def _timing_only(fs):
    """The frame set with its frames' times and sequences but not their images (doctor keeps
    every set it reads for the sync figures)."""
    import dataclasses

    from drivers.source import Frame

    frames = tuple(None if f is None else Frame(f.camera, None, f.capture_ns, f.sequence) for f in fs.frames)
    return dataclasses.replace(fs, frames=frames)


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
    """Sync skew, drift, interval jitter and drops: the same figures as the live stats' ``sync``
    (drivers.sync_meter.SyncMeter, over every frame set read here as one window)."""
    from drivers.sync_meter import sync_figures

    from appliance.pipeline.build import sync_tolerance_ns

    fps = min(c.fps for c in cap.cameras) or 30.0
    tol_ns = sync_tolerance_ns(cfg, fps)
    if len(cap.cameras) < 2:
        return Check("sync", PASS, "one camera: nothing to synchronise")
    fig = sync_figures(cap.timing, [c.name for c in cap.cameras], tol_ns, cap.counts)
    data = fig.to_dict()
    if fig.worst is None:
        return Check("sync", SKIP, "no frame set with two views", data=data)
    worst = fig.worst
    cam = fig.cameras[worst]
    detail = (f"skew median {abs(cam.skew_ms):.2f} ms at worst ({worst}), p95 {fig.skew_p95_ms:.2f} ms "
              f"(tolerance {fig.tolerance_ms:.1f} ms)")
    drifts = [abs(c.drift_ms) for c in fig.cameras.values() if c.drift_ms is not None]
    jitters = [c.jitter_ms for c in fig.cameras.values() if c.jitter_ms is not None]
    if drifts:
        detail += f", drift {max(drifts):.2f} ms over {fig.span_s:.1f} s"
    if jitters:
        detail += f", interval jitter {max(jitters):.2f} ms"
    dropped = sum(c.dropped for c in fig.cameras.values())
    if dropped:
        detail += f", {dropped} frames dropped"
    fix = ("hardware sync: check the trigger cable; software sync: cameras free-run, so lower the USB "
           "load or raise source.v4l2.sync_tolerance_ms")
    if fig.warnings:
        detail += "; " + "; ".join(w.text for w in fig.warnings)
    if any(w.kind == "skew" for w in fig.warnings):
        return Check("sync", FAIL, detail, fix, data)
    if fig.warnings:
        return Check("sync", WARN, detail, fix, data)
    return Check("sync", PASS, detail, data=data)
