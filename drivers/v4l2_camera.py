"""One live V4L2 camera (drivers/v4l2.py's V4L2Source groups them into an array): opened by
ioctl (drivers/v4l2_ioctl.py, the default) or through OpenCV's CAP_V4L2, its buffer times on
CLOCK_MONOTONIC, its counters, and the back-off between reopen attempts.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Callable

import cv2

import numpy as np

from . import v4l2_ioctl as vio
from .source import CameraInfo, EncodedFrame, Frame, SourceError
from .v4l2_device import Device

# one logger for live capture, the camera's and the array's lines alike (the journal's filter)
log = logging.getLogger("drivers.v4l2")

FOURCCS = ("MJPG", "YUYV")
BACKENDS = ("ioctl", "opencv")
MAX_TIMESTAMP_AGE_NS = vio.MAX_TIMESTAMP_AGE_NS


def buffer_time_to_monotonic_ns(pos_msec: float, mono_now_ns: int, real_now_ns: int,
                                max_age_ns: int = MAX_TIMESTAMP_AGE_NS) -> int | None:
    """A V4L2 buffer timestamp (ms, as CAP_PROP_POS_MSEC gives it) on CLOCK_MONOTONIC, in ns.

    UVC and most drivers stamp buffers with CLOCK_MONOTONIC (the clock of
    time.monotonic_ns); some older ones with CLOCK_REALTIME, which is moved
    over by the current offset between the two clocks. mono_now_ns and
    real_now_ns are both clocks read just after the buffer was dequeued.
    Returns None when the time is 0 (no timestamp yet) or plausible on neither
    clock (in the future, or older than max_age_ns): use the receive time then.
    """
    if not pos_msec or pos_msec < 0:
        return None
    # The kernel's timeval has microseconds; rounding there undoes the double's error
    # (a wall-clock time in ms is ~1.7e12, whose last bits are below 1 us).
    return vio.to_monotonic_ns(round(pos_msec * 1000) * 1000, mono_now_ns, real_now_ns, max_age_ns)


class Backoff:
    """Exponential back-off between reopen attempts: initial_s, doubled per failure, capped at max_s."""

    def __init__(self, initial_s: float = 0.5, max_s: float = 30.0, factor: float = 2.0):
        self.initial_ns = int(initial_s * 1e9)
        self.max_ns = int(max_s * 1e9)
        self.factor = factor
        self.delay_ns = self.initial_ns
        self.next_ns = 0
        self.failures = 0

    def failed(self, now_ns: int) -> int:
        """Record a failure at now_ns; returns the wait before the next attempt, ns."""
        wait = self.delay_ns
        self.next_ns = now_ns + wait
        self.failures += 1
        self.delay_ns = min(int(self.delay_ns * self.factor), self.max_ns)
        return wait

    def due(self, now_ns: int) -> bool:
        return now_ns >= self.next_ns

    def reset(self) -> None:
        self.delay_ns = self.initial_ns
        self.next_ns = 0
        self.failures = 0


@dataclass
class CameraStats:
    """Per-camera counters, cheap and always on."""

    frames: int = 0
    dropped: int = 0          # gaps in the frame sequence (the driver's; opencv: estimated)
    corrupt: int = 0          # buffers the driver flagged as in error (V4L2_BUF_FLAG_ERROR), skipped
    lost: int = 0             # times the camera stopped delivering
    reopen_attempts: int = 0
    reopened: int = 0
    untimed: int = 0          # frames without a usable buffer timestamp (receive time used)
    last_error: str = ""


class V4L2Camera:
    """One V4L2 camera: device node (or index), format and exposure as in the config.

    fourcc: "MJPG" or "YUYV". width/height: px. fps: requested rate.
    exposure_us: manual exposure in microseconds (sent in UVC's 100 us units;
      None leaves auto exposure). gain: raw driver units (None leaves it).
    retrieve() gives Frames of shape (height, width, 3) uint8 BGR.
    locate: called on every open() for the node to open now (e.g. drivers.sysfs.locate by
      serial or USB port), so a camera replugged under another /dev/videoN is found there;
      it raises SourceError when the camera is not plugged in. None: always ``device``.
    backend: "ioctl" (drivers/v4l2_ioctl.py: the driver's own buffer sequence and timestamp;
      MJPG frames come out as EncodedFrame) or "opencv" (CAP_V4L2; sequence estimated).
    capture: makes the OpenCV capture object from the node (the opencv backend; tests give a
      stand-in with the same isOpened/set/get/grab/retrieve/release). Given, it implies opencv.
    """

    def __init__(self, name: str, device: str | int, width: int = 1280, height: int = 720,
                 fps: float = 30.0, fourcc: str = "MJPG", exposure_us: float | None = None,
                 gain: float | None = None, serial: str = "", buffers: int = 2,
                 read_timeout_ms: int = 1000, locate: Callable[[], str] | None = None,
                 capture: Callable[[str | int], object] | None = None, backend: str = "ioctl"):
        if fourcc not in FOURCCS:
            raise SourceError(f"camera {name}: fourcc {fourcc!r} is not one of {', '.join(FOURCCS)}")
        backend = "opencv" if capture is not None or isinstance(device, int) else backend
        if backend not in BACKENDS:
            raise SourceError(f"camera {name}: backend {backend!r} is not one of {', '.join(BACKENDS)}")
        self.backend = backend
        self.name, self.device, self.serial = name, device, serial
        self.width, self.height, self.fps, self.fourcc = int(width), int(height), float(fps), fourcc
        self.exposure_us, self.gain = exposure_us, gain
        self.buffers, self.read_timeout_ms = buffers, read_timeout_ms
        self.locate = locate
        self._capture = capture or (lambda dev: cv2.VideoCapture(dev, cv2.CAP_V4L2))
        self.stats = CameraStats()
        self._cap: cv2.VideoCapture | None = None
        self._dev: Device | None = None
        self._buf: vio.Buffer | None = None     # dequeued by grab(), handed back by retrieve()
        self._clock = vio.BufferClock()         # the buffer's own time and sequence (ioctl)
        self._last_ns: int | None = None
        self._sequence = -1

    @property
    def is_open(self) -> bool:
        return self._cap is not None or self._dev is not None

    def open(self) -> None:
        """Open and configure the device; SourceError naming it (and the fix) if that fails."""
        if self.locate is not None:
            self.device = self.locate()
        dev = self.device
        if isinstance(dev, str):
            if not os.path.exists(dev):
                raise SourceError(f"camera {self.name}: {dev} does not exist; is the camera "
                                  f"plugged in? (`ls -l /dev/easyvis /dev/video*`)")
            if not os.access(dev, os.R_OK | os.W_OK):
                raise SourceError(f"camera {self.name}: no permission to open {dev}; add the "
                                  f"service user to group 'video' or install udev/99-easyvis.rules")
        if self.backend == "ioctl":
            self._open_ioctl(dev)
            return
        cap = self._capture(dev)
        if not cap.isOpened():
            raise SourceError(f"camera {self.name}: OpenCV's V4L2 backend could not open {dev}; "
                              f"check it with `v4l2-ctl -d {dev} --all`")
        # Order matters to V4L2: format, then size, then rate.
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, self.buffers)      # few buffers = fresh frames
        cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.read_timeout_ms)  # a dead camera must not block 10 s
        if self.exposure_us is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)          # V4L2_EXPOSURE_MANUAL
            if not cap.set(cv2.CAP_PROP_EXPOSURE, self.exposure_us / 100):
                log.warning("camera %s: exposure not accepted", self.name, extra={"CAMERA": self.name})
        if self.gain is not None and not cap.set(cv2.CAP_PROP_GAIN, self.gain):
            log.warning("camera %s: gain not accepted", self.name, extra={"CAMERA": self.name})
        got_w, got_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (got_w, got_h) != (self.width, self.height):
            cap.release()
            raise SourceError(f"camera {self.name}: {dev} gives {got_w}x{got_h}, not the "
                              f"{self.width}x{self.height} {self.fourcc} asked; list its modes with "
                              f"`v4l2-ctl -d {dev} --list-formats-ext`")
        self._cap, self._last_ns, self._sequence = cap, None, -1

    def _open_ioctl(self, dev: str) -> None:
        d = Device(dev)
        fix = f"check it with `v4l2-ctl -d {dev} --all`"
        try:
            d.open()
        except OSError as e:
            raise SourceError(f"camera {self.name}: {dev} is not a V4L2 capture device ({e.strerror}); "
                              f"{fix}") from None
        try:
            got = d.set_format(vio.PixFormat(self.width, self.height, self.fourcc))
            if (got.width, got.height, got.fourcc) != (self.width, self.height, self.fourcc):
                raise SourceError(f"camera {self.name}: {dev} gives {got.width}x{got.height} "
                                  f"{got.fourcc}, not the {self.width}x{self.height} {self.fourcc} asked; "
                                  f"list its modes with `v4l2-ctl -d {dev} --list-formats-ext`")
            fps = d.set_fps(self.fps)
            if fps and abs(fps - self.fps) > 0.01 * self.fps:
                log.warning("camera %s: %s runs at %.2f fps, not the %.2f asked", self.name, dev, fps,
                            self.fps, extra={"CAMERA": self.name})
            if self.exposure_us is not None:
                d.set_control(vio.CID_EXPOSURE_AUTO, vio.EXPOSURE_MANUAL)
                if not d.set_control(vio.CID_EXPOSURE_ABSOLUTE, round(self.exposure_us / 100)):
                    log.warning("camera %s: exposure not accepted", self.name, extra={"CAMERA": self.name})
            if self.gain is not None and not d.set_control(vio.CID_GAIN, round(self.gain)):
                log.warning("camera %s: gain not accepted", self.name, extra={"CAMERA": self.name})
            d.start(max(2, self.buffers))
        except SourceError:
            d.close()
            raise
        except OSError as e:
            d.close()
            raise SourceError(f"camera {self.name}: {e.strerror}; {fix}") from None
        self._dev, self._buf = d, None
        self._clock.restart()       # STREAMON restarts the driver's count

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        if self._dev is not None:
            self._dev.close()
            self._dev, self._buf = None, None

    def grab(self) -> bool:
        """Dequeue the next buffer (no decode). False if the camera delivered nothing."""
        if self._dev is not None:
            return self._grab_ioctl()
        return self._cap is not None and self._cap.grab()

    def _grab_ioctl(self) -> bool:
        """Wait up to the read timeout for a buffer the driver filled without error."""
        deadline = time.monotonic() + self.read_timeout_ms / 1e3
        try:
            while True:
                buf = self._dev.dequeue()
                if buf is None:
                    left = deadline - time.monotonic()
                    if left <= 0 or not self._dev.wait(left):
                        return False
                    continue
                if buf.error or buf.bytesused == 0:
                    self.stats.corrupt += 1
                    self._clock.skip(buf)
                    self._dev.requeue(buf.index)
                    continue
                self._buf = buf
                return True
        except OSError:
            return False        # unplugged: ENODEV; the source closes it and looks for it again

    def retrieve(self) -> Frame | None:
        """Decode the grabbed buffer into a Frame with its monotonic capture_ns; None on failure."""
        if self._dev is not None:
            return self._retrieve_ioctl()
        if self._cap is None:
            return None
        ok, image = self._cap.retrieve()
        mono, real = time.monotonic_ns(), time.time_ns()
        if not ok or image is None:
            return None
        t_ns = buffer_time_to_monotonic_ns(self._cap.get(cv2.CAP_PROP_POS_MSEC), mono, real)
        if t_ns is None:
            t_ns = mono
            self.stats.untimed += 1
        # OpenCV does not expose the V4L2 buffer sequence: estimate it from the timestamps.
        step = 1
        if self._last_ns is not None:
            step = max(1, round((t_ns - self._last_ns) * self.fps / 1e9))
            self.stats.dropped += step - 1
        self._sequence += step
        self._last_ns = t_ns
        self.stats.frames += 1
        return Frame(self.name, image, t_ns, self._sequence)

    def _retrieve_ioctl(self) -> Frame | None:
        buf, self._buf = self._buf, None
        if buf is None:
            return None
        try:
            data = self._dev.data(buf)
            self._dev.requeue(buf.index)
        except (OSError, ValueError, IndexError):
            return None
        dropped, untimed = self._clock.dropped, self._clock.untimed
        t_ns, seq = self._clock.stamp(buf, time.monotonic_ns(), time.time_ns())
        self.stats.dropped += self._clock.dropped - dropped
        self.stats.untimed += self._clock.untimed - untimed
        self.stats.frames += 1
        if self.fourcc == "MJPG":
            return EncodedFrame(self.name, data, t_ns, seq)
        if len(data) < self.width * self.height * 2:
            return None
        yuyv = np.frombuffer(data, np.uint8, self.width * self.height * 2).reshape(self.height, self.width, 2)
        return Frame(self.name, cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV), t_ns, seq)

    def renumber(self, offset: int) -> None:
        """Shift the frame sequence by offset (re-alignment to a trigger's pulse count)."""
        self._sequence += offset
        self._clock.offset += offset

    def info(self) -> CameraInfo:
        return CameraInfo(self.name, self.width, self.height, self.fps, str(self.device),
                          self.serial, {"fourcc": self.fourcc, "open": self.is_open, "backend": self.backend})
