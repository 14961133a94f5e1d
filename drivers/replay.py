"""Playing a recorded session back as a CameraSource, with its real timing or as fast as possible.

Two layouts are read:

- ours (drivers.record): ``session.json`` + ``<camera>.mjpeg`` + ``timestamps.csv``
  with ``sync_index,camera,capture_ns,sequence,offset,size`` (where each JPEG lies);
  version 1 sessions have ``<camera>.avi`` (MJPG) and no offset,size. A session cut
  short (``complete`` false: the recorder was killed or the disk filled) replays up to
  its last whole row; a half-written row or JPEG at the end is left out;
- caliscope's: ``cam_<id>.mp4`` + ``timestamps.csv`` with
  ``sync_index,cam_id,frame_time`` (seconds). Its cameras are named ``cam_<id>``.

In both, the k-th row of a camera (in sync_index order) is the k-th frame of its
video, and the rows sharing a sync_index form one frame set (a camera without a
row there is a missing view). FrameSet.sequence is the recorded sync_index.
"""
from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable

import cv2
import numpy as np

from .record import SESSION_FILE, SESSION_FORMAT, TIMESTAMPS_FILE
from .source import CameraInfo, EncodedFrame, Frame, FrameSet, SourceError
from .sync import make_frameset


@dataclass(frozen=True)
class RecordedFrame:
    """One row of a timestamps file."""

    sync_index: int
    camera: str
    capture_ns: int
    sequence: int
    offset: int = -1        # byte offset and size of its JPEG in the camera's .mjpeg (version 2)
    size: int = -1


@dataclass
class Recording:
    """A session's layout and timestamps, read without decoding any video.

    sets: (sync_index, {camera: RecordedFrame}) in sync_index order.
    """

    directory: Path
    kind: str                       # "easyvis" or "caliscope"
    cameras: tuple[str, ...]
    files: dict[str, Path]
    sets: list[tuple[int, dict[str, RecordedFrame]]]
    fps: float
    meta: dict = field(default_factory=dict)
    config: Path | None = None
    calibration: Path | None = None

    def rows(self, camera: str) -> list[RecordedFrame]:
        return [s[camera] for _, s in self.sets if camera in s]


def _int(value: str, where: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise SourceError(f"{where}: {value!r} is not an integer") from None


def _group(rows: list[RecordedFrame], ts_path: Path) -> list[tuple[int, dict[str, RecordedFrame]]]:
    by_index: dict[int, dict[str, RecordedFrame]] = {}
    for r in rows:
        slot = by_index.setdefault(r.sync_index, {})
        if r.camera in slot:
            raise SourceError(f"{ts_path}: camera {r.camera} appears twice at sync_index "
                              f"{r.sync_index}; the file is corrupt")
        slot[r.camera] = r
    return sorted(by_index.items())


def _fps_from(sets: list[tuple[int, dict[str, RecordedFrame]]]) -> float:
    times = [int(np.median([r.capture_ns for r in s.values()])) for _, s in sets]
    if len(times) < 2:
        return 0.0
    return float(1e9 / np.median(np.diff(times)))


def _load_easyvis(d: Path) -> Recording:
    try:
        meta = json.loads((d / SESSION_FILE).read_text())
    except ValueError as exc:
        raise SourceError(f"{d / SESSION_FILE}: not JSON ({exc}); the session's metadata is damaged") from None
    if meta.get("format") != SESSION_FORMAT:
        raise SourceError(f"{d / SESSION_FILE}: format is {meta.get('format')!r}, "
                          f"expected {SESSION_FORMAT!r}")
    cameras = tuple(c["name"] for c in meta["cameras"])
    files = {c["name"]: d / c["file"] for c in meta["cameras"]}
    for cam, path in files.items():
        if not path.is_file():
            raise SourceError(f"{d}: video of camera {cam} is missing ({path.name})")
    ts_path = d / TIMESTAMPS_FILE
    complete = bool(meta.get("complete", True))
    text = ts_path.read_text() if ts_path.is_file() else ""
    if not complete and text and not text.endswith("\n"):
        text = text[:text.rfind("\n") + 1]     # a row cut by the crash
    rows = []
    indexed = meta.get("version", 1) >= 2
    ends = {c: files[c].stat().st_size for c in cameras}
    for n, row in enumerate(csv.DictReader(text.splitlines()), start=2):
        where = f"{ts_path}:{n}"
        if row["camera"] not in files:
            raise SourceError(f"{where}: camera {row['camera']!r} is not in {SESSION_FILE}")
        r = RecordedFrame(_int(row["sync_index"], where), row["camera"],
                          _int(row["capture_ns"], where), _int(row["sequence"], where),
                          *((_int(row["offset"], where), _int(row["size"], where)) if indexed else ()))
        if indexed and r.offset + r.size > ends[r.camera]:
            if not complete:
                break           # its JPEG did not reach the disk: the crash point
            raise SourceError(f"{where}: the frame of camera {r.camera} at bytes {r.offset}-"
                              f"{r.offset + r.size} is past the end of {files[r.camera].name} "
                              f"({ends[r.camera]} bytes); the session is damaged")
        rows.append(r)
    opt = {k: d / meta[k] if meta.get(k) else None for k in ("config", "calibration")}
    return Recording(d, "easyvis", cameras, files, _group(rows, ts_path), float(meta["fps"]),
                     meta, opt["config"], opt["calibration"])


def _load_caliscope(d: Path) -> Recording:
    ts_path = d / TIMESTAMPS_FILE
    raw = []
    with open(ts_path, newline="") as fh:
        for n, row in enumerate(csv.DictReader(fh), start=2):
            where = f"{ts_path}:{n}"
            try:
                t_ns = round(float(row["frame_time"]) * 1e9)
            except ValueError:
                raise SourceError(f"{where}: frame_time {row['frame_time']!r} is not a number") from None
            raw.append((_int(row["sync_index"], where), f"cam_{_int(row['cam_id'], where)}", t_ns))
    cameras = tuple(sorted({c for _, c, _ in raw}, key=lambda c: int(c[4:])))
    raw.sort(key=lambda r: r[0])
    counters = {c: 0 for c in cameras}
    rows = []
    for index, cam, t_ns in raw:
        rows.append(RecordedFrame(index, cam, t_ns, counters[cam]))
        counters[cam] += 1
    sets = _group(rows, ts_path)
    return Recording(d, "caliscope", cameras, {c: d / f"{c}.mp4" for c in cameras}, sets,
                     _fps_from(sets))


def load_recording(directory: str | os.PathLike) -> Recording:
    """Read a session's metadata and timestamps (ours or caliscope's); SourceError if neither."""
    d = Path(directory)
    if (d / SESSION_FILE).is_file():
        rec = _load_easyvis(d)
    elif (d / TIMESTAMPS_FILE).is_file():
        with open(d / TIMESTAMPS_FILE, newline="") as fh:
            header = next(csv.reader(fh), [])
        if header != ["sync_index", "cam_id", "frame_time"]:
            raise SourceError(f"{d / TIMESTAMPS_FILE}: columns {header} are neither ours "
                              f"(with {SESSION_FILE}) nor caliscope's (sync_index,cam_id,frame_time)")
        rec = _load_caliscope(d)
    else:
        raise SourceError(f"{d}: not a recorded session (no {SESSION_FILE} or {TIMESTAMPS_FILE}); "
                          f"record one with `appliance record`")
    for cam, path in rec.files.items():
        if not path.is_file():
            raise SourceError(f"{d}: video of camera {cam} is missing ({path.name})")
    if not rec.sets:
        raise SourceError(f"{d / TIMESTAMPS_FILE}: no frames recorded")
    if rec.kind == "easyvis" and rec.meta.get("version", 1) >= 2 and rec.meta.get("complete", True):
        for cam, path in rec.files.items():     # a complete session: every byte is a listed frame
            rows = rec.rows(cam)
            end = rows[-1].offset + rows[-1].size if rows else 0
            if path.stat().st_size != end:
                raise SourceError(f"{path}: has {path.stat().st_size} bytes but {TIMESTAMPS_FILE} lists "
                                  f"frames of camera {cam} up to byte {end}")
    return rec


class ReplaySource:
    """A recorded session as a CameraSource.

    realtime: deliver each set when its recorded time comes (relative to the
      first set, divided by speed); False = as fast as it decodes.
    loop: start again at the end, with sync_index and capture_ns continuing
      upwards; otherwise read() returns None at the end and `finished` is True.
    rebase: shift capture_ns so the first set is at the clock's time at the first
      read (latency measurable); default keeps the recorded times.
    Images are (H, W, 3) uint8 BGR at the recorded size.
    """

    def __init__(self, directory: str | os.PathLike, realtime: bool = True, speed: float = 1.0,
                 loop: bool = False, rebase: bool = False,
                 clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep):
        if speed <= 0:
            raise SourceError(f"replay speed must be > 0, got {speed}")
        self.recording = load_recording(directory)
        self.realtime, self.speed, self.loop, self.rebase = realtime, speed, loop, rebase
        self.clock, self.sleep = clock, sleep
        self.finished = False
        self._caps: dict[str, cv2.VideoCapture | BinaryIO] = {}   # a video, or an .mjpeg file
        self._sizes: dict[str, tuple[int, int]] = {}
        self._next = 0
        self._t0_wall: int | None = None
        self._loop_ns = 0           # added per pass when looping, keeps time increasing
        self._rebase_ns = 0
        self._index_shift = 0
        sets = self.recording.sets
        self._t_first = self._set_time(sets[0][1])
        last_gap = int(1e9 / self.recording.fps) if self.recording.fps else 0
        self._span_ns = self._set_time(sets[-1][1]) - self._t_first + last_gap
        self._index_span = sets[-1][0] - sets[0][0] + 1

    @staticmethod
    def _set_time(rows: dict[str, RecordedFrame]) -> int:
        return int(np.median(np.array([r.capture_ns for r in rows.values()], dtype=np.int64)))

    def _open_videos(self) -> None:
        self._release()
        rec = self.recording
        meta = {c["name"]: c for c in rec.meta.get("cameras", [])}
        for cam in rec.cameras:
            path = rec.files[cam]
            if path.suffix == ".mjpeg":     # JPEGs one after another, found by their offsets
                self._caps[cam] = open(path, "rb")
                self._sizes[cam] = (meta.get(cam, {}).get("width", 0), meta.get(cam, {}).get("height", 0))
                continue
            # Version 1 AVIs through OpenCV's own MJPEG reader (no FFmpeg); mp4 through FFmpeg.
            api = cv2.CAP_OPENCV_MJPEG if path.suffix == ".avi" else cv2.CAP_FFMPEG
            cap = cv2.VideoCapture(str(path), api)
            if not cap.isOpened():
                raise SourceError(f"{path}: cannot be opened as video")
            want = len(rec.rows(cam))
            have = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            if have > 0 and have != want:
                cap.release()
                raise SourceError(f"{path}: has {have} frames but {TIMESTAMPS_FILE} lists "
                                  f"{want} for camera {cam}")
            self._caps[cam] = cap
            self._sizes[cam] = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                                int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))

    def _release(self) -> None:
        for cap in self._caps.values():
            if isinstance(cap, cv2.VideoCapture):
                cap.release()
            else:
                cap.close()
        self._caps.clear()

    def open(self) -> None:
        self._open_videos()
        self._next, self._t0_wall, self.finished = 0, None, False
        self._loop_ns = self._rebase_ns = self._index_shift = 0

    def close(self) -> None:
        self._release()

    def describe(self) -> list[CameraInfo]:
        rec = self.recording
        meta = {c["name"]: c for c in rec.meta.get("cameras", [])}
        out = []
        for cam in rec.cameras:
            w, h = self._sizes.get(cam) or (meta.get(cam, {}).get("width", 0),
                                            meta.get(cam, {}).get("height", 0))
            out.append(CameraInfo(cam, w, h, rec.fps, str(rec.files[cam]),
                                  meta.get(cam, {}).get("serial", ""), {"recording": rec.kind}))
        return out

    def read(self, timeout_s: float = 1.0) -> FrameSet | None:
        """The next recorded set (at its time if realtime); None on timeout or at the end."""
        if not self._caps:
            raise SourceError(f"replay of {self.recording.directory}: read() before open()")
        if self._next >= len(self.recording.sets):
            if not self.loop:
                self.finished = True
                return None
            self._open_videos()
            self._next = 0
            self._loop_ns += self._span_ns
            self._index_shift += self._index_span
        index, rows = self.recording.sets[self._next]
        now = self.clock()
        if self._t0_wall is None:
            self._t0_wall = now
            self._rebase_ns = now - self._t_first if self.rebase else 0
        rel_ns = self._set_time(rows) + self._loop_ns - self._t_first
        due = self._t0_wall + int(rel_ns / self.speed)
        shift = self._loop_ns + self._rebase_ns
        if self.realtime and due - now > timeout_s * 1e9:
            self.sleep(timeout_s)
            return None
        frames: list[Frame | None] = []
        for cam in self.recording.cameras:
            r = rows.get(cam)
            if r is None:
                frames.append(None)
                continue
            if r.offset >= 0:
                fh = self._caps[cam]
                fh.seek(r.offset)
                frames.append(EncodedFrame(cam, fh.read(r.size), r.capture_ns + shift, r.sequence))
                continue
            ok, image = self._caps[cam].read()
            if not ok:
                raise SourceError(f"{self.recording.files[cam]}: ended before frame {r.sequence}")
            frames.append(Frame(cam, image, r.capture_ns + shift, r.sequence))
        self._next += 1
        if self.realtime:
            wait = due - self.clock()
            if wait > 0:
                self.sleep(wait / 1e9)
        return make_frameset(index + self._index_shift, self.recording.cameras, frames)

    def __iter__(self):
        """The remaining sets, to the end (without end when looping)."""
        while True:
            fs = self.read(timeout_s=3600.0)
            if fs is None:
                if self.finished:
                    return
                continue
            yield fs
