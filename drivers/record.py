"""Recording a session: what ``appliance record`` writes and drivers.replay reads back.

A session is one directory::

    session.json      format, version, cameras (name, file, size, fps, device, serial, frames),
                      fps, start_time (UTC ISO 8601), start_ns/end_ns (monotonic),
                      frame_sets, complete, stopped (why it ended), config and calibration names
    <camera>.mjpeg    the camera's JPEG frames one after another (an MJPEG stream:
                      ``ffplay -f mjpeg``), in capture order
    timestamps.csv    sync_index,camera,capture_ns,sequence,offset,size  (one row per frame:
                      where in its .mjpeg the frame's JPEG lies)
    <config>, <calibration>   copies of the files the session was taken with

A frame set with a missing view simply has no row (and no JPEG) for that camera.

Crash-safe: a killed recorder (kill -9, power cut, full disk) leaves a session that
replays up to its last checkpoint, at most ``checkpoint_s`` before the end. Every
checkpoint the JPEGs are synced first, then their timestamps rows are appended and
synced, then session.json is replaced (written aside, renamed), so no row ever points
at bytes that are not on disk and session.json's counts are those of the rows.
``complete`` is false until close(): a session cut short says so. A JPEG written
after the last checkpoint is bytes past the last row, which a reader ignores. The
camera's own JPEG (MJPEG) is stored as it came; pixels are encoded at ``quality``.

Version 1 sessions (one MJPG AVI per camera) are still read by drivers.replay.
"""
from __future__ import annotations

import datetime as dt
import errno
import json
import os
import re
import shutil
import time
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from .source import CameraInfo, EncodedFrame, FrameSet, SourceError

SESSION_FORMAT = "easyvis-session"
SESSION_VERSION = 2         # 2: <camera>.mjpeg with offset,size in timestamps.csv; 1: MJPG AVIs
SESSION_FILE = "session.json"
TIMESTAMPS_FILE = "timestamps.csv"
TIMESTAMP_COLUMNS = ("sync_index", "camera", "capture_ns", "sequence", "offset", "size")
CHECKPOINT_S = 1.0
# O_APPEND: after a full disk is cut back (ftruncate) to the last whole row, a write goes on from there
_APPEND = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND


def camera_filename(camera: str) -> str:
    """The video file of a camera: ``array0/cam3`` -> ``array0_cam3.mjpeg``."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", camera) + ".mjpeg"


class DiskFull(SourceError):
    """The disk holding a session filled up (ENOSPC), or the file-size limit was hit (EFBIG).
    file: the session file being written; errno and reason: the OS's."""

    def __init__(self, message: str, file: str = "", errno_: int = errno.ENOSPC):
        super().__init__(message)
        self.file, self.errno, self.reason = file, errno_, os.strerror(errno_)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _write_json(path: Path, data: dict) -> None:
    """Write aside, sync, rename: a reader (or a crash) sees the old file or the new one, never
    half of one; when the disk is full the old one stays and no .tmp is left behind."""
    tmp = path.with_suffix(".json.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            _write_all(fd, (json.dumps(data, indent=2) + "\n").encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class SessionWriter:
    """Writes FrameSets of a source into a session directory (layout in the module docstring).

    cameras: the source's describe(); a frame with pixels must be (height, width, 3) uint8
      BGR of its camera, a JPEG frame (EncodedFrame) is stored as it is.
    fps: the nominal rate stored in session.json (default: the cameras' highest fps).
    config_path / calibration_path: copied into the session, names recorded.
    quality: JPEG quality, 0-100, for frames that come as pixels.
    overwrite: allow a directory that already holds a session.
    checkpoint_s: how often (wall clock) what was written is made durable (see above).
    Use as a context manager, or open() ... write(fs) ... close(). A full disk raises
    DiskFull from write(); close() then keeps the last checkpoint and raises nothing.
    """

    def __init__(self, directory: str | os.PathLike, cameras: Sequence[CameraInfo],
                 fps: float | None = None, config_path: str | os.PathLike | None = None,
                 calibration_path: str | os.PathLike | None = None, quality: int = 95,
                 overwrite: bool = False, checkpoint_s: float = CHECKPOINT_S,
                 clock: Callable[[], float] = time.monotonic):
        if not cameras:
            raise SourceError(f"session {directory}: no cameras to record")
        names = [c.name for c in cameras]
        files = [camera_filename(n) for n in names]
        if len(set(files)) != len(files):
            raise SourceError(f"session {directory}: camera names {names} collide as file names")
        self.directory = Path(directory)
        self.cameras = list(cameras)
        self.fps = float(fps or max(c.fps for c in cameras))
        self.config_path = Path(config_path) if config_path else None
        self.calibration_path = Path(calibration_path) if calibration_path else None
        self.quality = int(quality)
        self.overwrite = overwrite
        self.checkpoint_s, self.clock = float(checkpoint_s), clock
        self.frame_sets = 0                     # as of the last checkpoint: what a reader gets
        self.frames = {n: 0 for n in names}
        self.stopped = ""                       # why the recording ended, for session.json
        self._index = {c.name: c for c in cameras}
        self._fds: dict[str, int] = {}
        self._offsets = {n: 0 for n in names}
        self._csv_fd: int | None = None
        self._csv_size = 0                      # bytes of whole rows in timestamps.csv
        self._rows: list[str] = []              # since the last checkpoint
        self._pending_sets = 0
        self._pending_frames = {n: 0 for n in names}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._durable_end_ns: int | None = None
        self._start_time = ""
        self._next_checkpoint = 0.0
        self._broken: DiskFull | None = None

    def _meta(self, complete: bool) -> dict:
        return {
            "format": SESSION_FORMAT, "version": SESSION_VERSION,
            "fps": self.fps, "start_time": self._start_time,
            "start_ns": self._start_ns if self.frame_sets else None, "end_ns": self._durable_end_ns,
            "frame_sets": self.frame_sets, "complete": complete, "stopped": self.stopped,
            "cameras": [{"name": c.name, "file": camera_filename(c.name), "width": c.width,
                         "height": c.height, "fps": c.fps, "device": c.device, "serial": c.serial,
                         "frames": self.frames[c.name]} for c in self.cameras],
            "config": self.config_path.name if self.config_path else None,
            "calibration": self.calibration_path.name if self.calibration_path else None,
        }

    @property
    def seconds(self) -> float:
        """Capture time from the first to the last frame set a reader gets (the last checkpoint)."""
        if not self.frame_sets or self._start_ns is None or self._durable_end_ns is None:
            return 0.0
        return (self._durable_end_ns - self._start_ns) / 1e9

    def _full(self, exc: OSError, file: str) -> DiskFull:
        return DiskFull(f"session {self.directory}: writing {file} failed: {os.strerror(exc.errno)}",
                        file, exc.errno)

    def open(self) -> "SessionWriter":
        d = self.directory
        if (d / SESSION_FILE).exists() and not self.overwrite:
            raise SourceError(f"session {d} already exists; choose a new directory "
                              f"or pass overwrite")
        try:
            d.mkdir(parents=True, exist_ok=True)
            for src in (self.config_path, self.calibration_path):
                if src is not None:
                    if not src.is_file():
                        raise SourceError(f"session {d}: cannot copy {src}: no such file")
                    shutil.copy2(src, d / src.name)
            for cam in self.cameras:
                self._fds[cam.name] = os.open(d / camera_filename(cam.name), _APPEND, 0o644)
            self._csv_fd = os.open(d / TIMESTAMPS_FILE, _APPEND, 0o644)
            header = (",".join(TIMESTAMP_COLUMNS) + "\n").encode()
            _write_all(self._csv_fd, header)
            self._csv_size = len(header)
            self._start_time = dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")
            _write_json(d / SESSION_FILE, self._meta(complete=False))
        except OSError as exc:
            self._close_files()
            if exc.errno in (errno.ENOSPC, errno.EFBIG):
                raise self._full(exc, Path(exc.filename or SESSION_FILE).name) from None
            raise SourceError(f"session {d}: cannot write there: {exc.strerror} "
                              f"({exc.filename or d}); is the disk writable?") from None
        self._next_checkpoint = self.clock() + self.checkpoint_s
        return self

    def _jpeg(self, frame, cam: CameraInfo) -> bytes:
        if isinstance(frame, EncodedFrame):
            return frame.jpeg                   # the camera's own JPEG: no second encoding
        shape = (cam.height, cam.width, 3)
        img = frame.image
        if img.shape != shape or img.dtype != np.uint8:
            raise SourceError(f"session {self.directory}: camera {cam.name} image is "
                              f"{img.shape} {img.dtype}, expected {shape} uint8")
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise SourceError(f"session {self.directory}: camera {cam.name}: JPEG encoding failed")
        return buf.tobytes()

    def write(self, frameset: FrameSet) -> None:
        """Append one frame set: each present view's JPEG to its file, its timestamps row kept
        for the next checkpoint. DiskFull when the disk is full (the session stays replayable)."""
        if self._csv_fd is None:
            raise SourceError(f"session {self.directory}: write() before open()")
        if self._broken is not None:
            raise self._broken
        jpegs = []
        for frame in frameset.frames:
            if frame is None:
                continue
            cam = self._index.get(frame.camera)
            if cam is None:
                raise SourceError(f"session {self.directory}: frame from camera {frame.camera!r}, "
                                  f"which is not in the session ({', '.join(self._index)})")
            jpegs.append((frame, self._jpeg(frame, cam)))
        for frame, jpeg in jpegs:
            fd, at = self._fds[frame.camera], self._offsets[frame.camera]
            try:
                _write_all(fd, jpeg)
            except OSError as exc:
                if exc.errno not in (errno.ENOSPC, errno.EFBIG):
                    raise
                self._broken = self._full(exc, camera_filename(frame.camera))
                self._salvage()
                raise self._broken from None
            self._offsets[frame.camera] = at + len(jpeg)
            self._rows.append(f"{frameset.sequence},{frame.camera},{frame.capture_ns},{frame.sequence},"
                              f"{at},{len(jpeg)}\n")
            self._pending_frames[frame.camera] += 1
        if self._start_ns is None:
            self._start_ns = frameset.capture_ns
        self._end_ns = frameset.capture_ns
        self._pending_sets += 1
        if self.clock() >= self._next_checkpoint:
            try:
                self.checkpoint()
            except DiskFull:
                self._salvage()
                raise

    def checkpoint(self, complete: bool = False) -> None:
        """Make what was written durable: JPEGs synced, their rows appended and synced, then
        session.json with the counts of those rows. DiskFull if the disk is full."""
        try:
            for fd in self._fds.values():
                os.fsync(fd)
            if self._rows:
                rows = "".join(self._rows).encode()
                _write_all(self._csv_fd, rows)
                os.fsync(self._csv_fd)
                self._csv_size += len(rows)
            self._rows.clear()
            self.frame_sets += self._pending_sets
            for n, k in self._pending_frames.items():
                self.frames[n] += k
                self._pending_frames[n] = 0
            self._pending_sets = 0
            self._durable_end_ns = self._end_ns
            _write_json(self.directory / SESSION_FILE, self._meta(complete))
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EFBIG):
                raise
            try:                # no half row: a retry (or a reader) starts after the last whole one
                os.ftruncate(self._csv_fd, self._csv_size)
            except OSError:
                pass
            file = TIMESTAMPS_FILE if self._rows else SESSION_FILE
            self._broken = self._broken or self._full(exc, file)
            raise self._broken from None
        self._next_checkpoint = self.clock() + self.checkpoint_s

    def _salvage(self) -> None:
        """After a full disk: hand back the space of the half-written JPEGs (bytes past the last
        whole frame) and try once to keep the frames since the last checkpoint; if even that does
        not fit, the last checkpoint is the session."""
        for name, fd in self._fds.items():
            try:
                os.ftruncate(fd, self._offsets[name])
            except OSError:
                pass
        self.stopped = self.stopped or "the disk is full"
        try:
            self.checkpoint()
        except DiskFull:
            self._rows.clear()

    def _close_files(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()
        if self._csv_fd is not None:
            os.close(self._csv_fd)
            self._csv_fd = None

    def close(self) -> None:
        """The last checkpoint, marked complete; nothing raised when the disk is full (what
        the last checkpoint holds is the session then)."""
        if self._csv_fd is None:
            return
        try:
            if self._broken is None:
                self.checkpoint(complete=True)
        except DiskFull:
            pass
        finally:
            self._close_files()

    def __enter__(self) -> "SessionWriter":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
