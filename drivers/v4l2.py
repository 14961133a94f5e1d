"""Live capture from V4L2 cameras: by ioctl (drivers/v4l2_ioctl.py, the default) or through
OpenCV's CAP_V4L2 backend.

The ioctl backend reads each buffer the driver hands back (VIDIOC_DQBUF): its own sequence
(frame N since STREAMON; a gap is a frame the driver dropped, counted) and its own timestamp
(UVC: CLOCK_MONOTONIC at the start of exposure). MJPEG frames stay JPEG bytes until used
(EncodedFrame), so a frame set dropped as stale is never decoded. The OpenCV backend, the
fallback (``backend="opencv"``), hides both: its time is CAP_PROP_POS_MSEC moved onto
CLOCK_MONOTONIC, and its sequence is estimated from the time between frames.

Every camera is grabbed before any is retrieved (grab only dequeues a buffer; retrieve
copies or decodes it). A camera that stops delivering is closed and reopened with
exponential back-off while the others go on; its view comes out of the synchroniser as
missing and is counted.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque
from typing import Callable, Sequence

from .source import CameraInfo, Frame, FrameSet, SourceError
from .sync import HardwareSync, SoftwareSync
# the camera's parts, named here too for the callers of drivers.v4l2
from .v4l2_camera import (BACKENDS, FOURCCS, MAX_TIMESTAMP_AGE_NS, Backoff, CameraStats,  # noqa: F401
                          V4L2Camera, buffer_time_to_monotonic_ns)

log = logging.getLogger(__name__)

class V4L2Source:
    """A trocar array of V4L2Cameras behind the CameraSource protocol.

    sync: SoftwareSync / HardwareSync over the camera names; default a
      SoftwareSync with half the frame period as tolerance (HardwareSync when a
      trigger is given).
    trigger: a drivers.usb.HardwareTrigger (or ArrayTriggers) started after every camera
      streams. If it cannot start (the array's USB side unplugged) open() fails, unless
      wait_for_cameras: then it is logged and tried again with the cameras' back-off.
    require_all: open() fails unless every camera opens; otherwise the missing
      ones are retried with back-off (at least one must open).
    wait_for_cameras: open() fails for no camera, even with none there: each missing one
      is logged and retried with back-off (a daemon that must outlive an unplugged array).
    """

    def __init__(self, cameras: Sequence[V4L2Camera], sync: SoftwareSync | HardwareSync | None = None,
                 trigger=None, require_all: bool = True, backoff_initial_s: float = 0.5,
                 backoff_max_s: float = 30.0, clock: Callable[[], int] = time.monotonic_ns,
                 wait_for_cameras: bool = False):
        if not cameras:
            raise SourceError("V4L2Source: no cameras configured")
        self.cameras = list(cameras)
        names = [c.name for c in cameras]
        fps = min(c.fps for c in cameras)
        if sync is None:
            sync = (HardwareSync(names) if trigger is not None
                    else SoftwareSync(names, tolerance_ns=int(0.5e9 / fps)))
        self.sync, self.trigger, self.require_all = sync, trigger, require_all
        self.wait_for_cameras = wait_for_cameras
        self.clock = clock
        self._period_ns = int(1e9 / fps)
        self._backoff = {c.name: Backoff(backoff_initial_s, backoff_max_s) for c in cameras}
        self._ready: deque[FrameSet] = deque()
        self._last_set: FrameSet | None = None
        self._realign: set[str] = set()
        self._trigger_backoff = Backoff(backoff_initial_s, backoff_max_s)
        self._trigger_error = ""

    def _start_trigger(self, count: bool = True) -> bool:
        """Start the trigger if it is not running; False (logged, retried later) if it fails."""
        if self.trigger is None or getattr(self.trigger, "running", False):
            return True
        try:
            self.trigger.start()
        except SourceError as e:
            if count and str(e) != self._trigger_error:
                log.warning("hardware trigger not started, retrying with back-off: %s", e)
            self._trigger_error = str(e)
            self._trigger_backoff.failed(self.clock())
            return False
        if self._trigger_error:
            log.info("hardware trigger started after %d attempt(s)", self._trigger_backoff.failures)
        self._trigger_error = ""
        self._trigger_backoff.reset()
        return True

    def open(self) -> None:
        errors = []
        for cam in self.cameras:
            try:
                cam.open()
            except SourceError as e:
                errors.append(str(e))
                self._lost(cam, str(e), count=False)
                if self.wait_for_cameras:
                    log.warning("camera %s missing at start, retrying with back-off: %s", cam.name, e,
                                extra={"CAMERA": cam.name})
        if errors and not self.wait_for_cameras and (self.require_all or len(errors) == len(self.cameras)):
            self.close()
            raise SourceError("\n".join(errors))
        if not self._start_trigger(count=self.wait_for_cameras) and not self.wait_for_cameras:
            self.close()
            raise SourceError(self._trigger_error)

    def close(self) -> None:
        if self.trigger is not None and getattr(self.trigger, "running", False):
            try:
                self.trigger.stop()
            except SourceError as e:     # its USB side already gone: nothing to stop
                log.warning("hardware trigger not stopped: %s", e)
        for cam in self.cameras:
            cam.close()

    def describe(self) -> list[CameraInfo]:
        return [c.info() for c in self.cameras]

    def stats(self) -> dict[str, CameraStats]:
        return {c.name: c.stats for c in self.cameras}

    def sync_counts(self) -> dict[str, dict[str, int]]:
        """Per camera, what the live sync figures show beside the frame sets' own: the driver's
        dropped and corrupt buffers, frames late for their set, and with the trigger those out
        of the tolerance and the pulse slips (drivers.sync_meter.SyncMeter.figures' counts)."""
        st = self.sync.stats
        out = {}
        for c in self.cameras:
            row = {"driver_dropped": c.stats.dropped, "corrupt": c.stats.corrupt,
                   "late": st.late.get(c.name, 0)}
            if isinstance(self.sync, HardwareSync):
                row["out_of_tolerance"] = st.out_of_tolerance.get(c.name, 0)
                row["slips"] = st.slips.get(c.name, 0)
            out[c.name] = row
        return out

    def missing(self) -> dict[str, str]:
        """The cameras not open now, each with why (its last error)."""
        return {c.name: c.stats.last_error for c in self.cameras if not c.is_open}

    def _lost(self, cam: V4L2Camera, why: str, count: bool = True) -> None:
        cam.close()
        cam.stats.last_error = why
        if count:
            cam.stats.lost += 1
            log.warning("camera %s lost: %s", cam.name, why, extra={"CAMERA": cam.name})
        self._backoff[cam.name].failed(self.clock())

    def _reopen_due(self) -> None:
        for cam in self.cameras:
            backoff = self._backoff[cam.name]
            if cam.is_open or not backoff.due(self.clock()):
                continue
            cam.stats.reopen_attempts += 1
            try:
                cam.open()
            except SourceError as e:
                cam.stats.last_error = str(e)
                backoff.failed(self.clock())
                continue
            log.info("camera %s open at %s after %d attempt(s)", cam.name, cam.device,
                     backoff.failures, extra={"CAMERA": cam.name})
            backoff.reset()
            cam.stats.reopened += 1
            self._realign.add(cam.name)

    def _aligned(self, frame: Frame) -> Frame:
        """In trigger mode, renumber a reopened camera's frames onto the pulse count of the others."""
        if frame.camera not in self._realign or not isinstance(self.sync, HardwareSync):
            return frame
        self._realign.discard(frame.camera)
        self.sync.reset_camera(frame.camera)
        if self._last_set is None:
            return frame
        pulses = round((frame.capture_ns - self._last_set.capture_ns) / self._period_ns)
        offset = self._last_set.sequence + pulses - frame.sequence
        next(c for c in self.cameras if c.name == frame.camera).renumber(offset)
        return dataclasses.replace(frame, sequence=frame.sequence + offset)

    def read(self, timeout_s: float = 1.0) -> FrameSet | None:
        """The next frame set, or None after timeout_s without one."""
        deadline = self.clock() + int(timeout_s * 1e9)
        while not self._ready:
            self._reopen_due()
            if self.trigger is not None and self._trigger_error and self._trigger_backoff.due(self.clock()):
                self._start_trigger()
            live = [c for c in self.cameras if c.is_open]
            if not live:
                wake = min(b.next_ns for b in self._backoff.values())
                if self.clock() >= deadline:
                    return None
                time.sleep(max(0.0, min(wake, deadline) - self.clock()) / 1e9)
                continue
            grabbed = []
            for cam in live:     # every grab before any retrieve: keeps the round tight
                if cam.grab():
                    grabbed.append(cam)
                else:
                    self._lost(cam, "no frame within the read timeout")
            for cam in grabbed:
                frame = cam.retrieve()
                if frame is None:
                    self._lost(cam, "frame could not be decoded")
                    continue
                self._ready.extend(self.sync.push(self._aligned(frame)))
            self._ready.extend(self.sync.poll(self.clock()))
            if not self._ready and self.clock() >= deadline:
                return None
        self._last_set = self._ready.popleft()
        return self._last_set
