"""Recording a session: what ``appliance record`` writes and drivers.replay reads back.

A session is one directory::

    session.json      format, version, cameras (name, file, size, fps, device, serial),
                      fps, start_time (UTC ISO 8601), start_ns/end_ns (monotonic),
                      frame_sets, complete, config and calibration file names
    <camera>.avi      MJPG, one per camera, frames in capture order
    timestamps.csv    sync_index,camera,capture_ns,sequence  (one row per frame written)
    <config>, <calibration>   copies of the files the session was taken with

A frame set with a missing view simply has no row (and no video frame) for that
camera. ``complete`` is false until close(): a session cut short by a crash
says so.
"""
from __future__ import annotations

import csv
import datetime as dt
import json
import os
import re
import shutil
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .source import CameraInfo, FrameSet, SourceError

SESSION_FORMAT = "easyvis-session"
SESSION_VERSION = 1
SESSION_FILE = "session.json"
TIMESTAMPS_FILE = "timestamps.csv"
TIMESTAMP_COLUMNS = ("sync_index", "camera", "capture_ns", "sequence")


def camera_filename(camera: str) -> str:
    """The video file of a camera: ``array0/cam3`` -> ``array0_cam3.avi``."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", camera) + ".avi"


def _write_json(path: Path, data: dict) -> None:
    # Write then rename, so a reader never sees half a file.
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


class SessionWriter:
    """Writes FrameSets of a source into a session directory (layout in the module docstring).

    cameras: the source's describe(); every frame's image must be
      (height, width, 3) uint8 BGR of its camera.
    fps: the nominal rate stored in session.json and the AVI headers
      (default: the cameras' highest fps).
    config_path / calibration_path: copied into the session, names recorded.
    quality: MJPG quality, 0-100.
    overwrite: allow a directory that already holds a session.
    Use as a context manager, or open() ... write(fs) ... close().
    """

    def __init__(self, directory: str | os.PathLike, cameras: Sequence[CameraInfo],
                 fps: float | None = None, config_path: str | os.PathLike | None = None,
                 calibration_path: str | os.PathLike | None = None, quality: int = 95,
                 overwrite: bool = False):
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
        self.frame_sets = 0
        self.frames = {n: 0 for n in names}
        self._index = {c.name: c for c in cameras}
        self._writers: dict[str, cv2.VideoWriter] = {}
        self._csv_file = None
        self._csv = None
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._start_time = ""

    def _meta(self, complete: bool) -> dict:
        return {
            "format": SESSION_FORMAT, "version": SESSION_VERSION,
            "fps": self.fps, "start_time": self._start_time,
            "start_ns": self._start_ns, "end_ns": self._end_ns,
            "frame_sets": self.frame_sets, "complete": complete,
            "cameras": [{"name": c.name, "file": camera_filename(c.name), "width": c.width,
                         "height": c.height, "fps": c.fps, "device": c.device, "serial": c.serial,
                         "frames": self.frames[c.name]} for c in self.cameras],
            "config": self.config_path.name if self.config_path else None,
            "calibration": self.calibration_path.name if self.calibration_path else None,
        }

    def open(self) -> "SessionWriter":
        d = self.directory
        if (d / SESSION_FILE).exists() and not self.overwrite:
            raise SourceError(f"session {d} already exists; choose a new directory "
                              f"or pass overwrite")
        d.mkdir(parents=True, exist_ok=True)
        for src in (self.config_path, self.calibration_path):
            if src is not None:
                if not src.is_file():
                    raise SourceError(f"session {d}: cannot copy {src}: no such file")
                shutil.copy2(src, d / src.name)
        fourcc = cv2.VideoWriter.fourcc(*"MJPG")
        for cam in self.cameras:
            path = d / camera_filename(cam.name)
            # OpenCV's own MJPEG writer: no FFmpeg needed, and it honours the quality setting.
            w = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, fourcc, self.fps,
                                (cam.width, cam.height), [cv2.VIDEOWRITER_PROP_QUALITY, self.quality])
            if not w.isOpened():
                self.close()
                raise SourceError(f"session {d}: cannot write {path.name}; is the disk writable?")
            self._writers[cam.name] = w
        self._csv_file = open(d / TIMESTAMPS_FILE, "w", newline="")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(TIMESTAMP_COLUMNS)
        self._start_time = dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")
        _write_json(d / SESSION_FILE, self._meta(complete=False))
        return self

    def write(self, frameset: FrameSet) -> None:
        """Append one frame set: each present view to its video, one timestamps row per view."""
        if self._csv is None:
            raise SourceError(f"session {self.directory}: write() before open()")
        for frame in frameset.frames:
            if frame is None:
                continue
            cam = self._index.get(frame.camera)
            if cam is None:
                raise SourceError(f"session {self.directory}: frame from camera {frame.camera!r}, "
                                  f"which is not in the session ({', '.join(self._index)})")
            shape = (cam.height, cam.width, 3)
            img = frame.image
            # VideoWriter drops a wrongly sized frame without a word; catch it here.
            if img.shape != shape or img.dtype != np.uint8:
                raise SourceError(f"session {self.directory}: camera {cam.name} image is "
                                  f"{img.shape} {img.dtype}, expected {shape} uint8")
            self._writers[cam.name].write(img)
            self._csv.writerow((frameset.sequence, cam.name, frame.capture_ns, frame.sequence))
            self.frames[cam.name] += 1
        if self._start_ns is None:
            self._start_ns = frameset.capture_ns
        self._end_ns = frameset.capture_ns
        self.frame_sets += 1

    def close(self) -> None:
        for w in self._writers.values():
            w.release()
        self._writers.clear()
        if self._csv_file is not None:
            self._csv_file.close()
            self._csv_file = self._csv = None
            _write_json(self.directory / SESSION_FILE, self._meta(complete=True))

    def __enter__(self) -> "SessionWriter":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
