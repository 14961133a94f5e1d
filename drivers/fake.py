"""A fake trocar array: replays a pre-rendered clip of frame sets at a frame rate.

The clip (JPEG bytes per view, so a long clip stays small in memory) is made by
the caller — the appliance renders it with its simulator — and looped. Like a
real array it has per-camera clock offsets, timestamp jitter, dropped frames and
a hardware-synced mode in which every view shares one exposure time.
Frame set ``sequence`` n shows clip frame ``clip_frame(n, len(clip), bounce)``: wrapped
(n % len(clip)), or played forward and back so that the tools never jump.
"""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from .source import CameraInfo, EncodedFrame, Frame, FrameSet, SourceError


def clip_frame(seq: int, n: int, bounce: bool = False) -> int:
    """The clip frame that frame set ``seq`` shows, of ``n``: 0, 1, ..., n-1, 0, ... wrapped, or
    0, 1, ..., n-1, n-2, ..., 1, 0, 1, ... bounced."""
    if not bounce or n < 2:
        return seq % n
    k = seq % (2 * n - 2)
    return k if k < n else 2 * n - 2 - k


class FakeTrocarArray:
    """CameraSource over a clip: clip[i][v] is the JPEG (bytes) or BGR image of view v."""

    def __init__(self, cameras: Sequence[str], clip: Sequence[Sequence[bytes | np.ndarray]],
                 fps: float = 30.0, synced: bool = True, clock_offset_ns: dict[str, int] | None = None,
                 jitter_ns: int = 0, drop_rate: float = 0.0, seed: int = 0, realtime: bool = True,
                 size: tuple[int, int] = (640, 480), stalled: Sequence[str] = (), bounce: bool = False,
                 stalled_file: str | os.PathLike = ""):
        if not clip:
            raise SourceError("fake array: the clip is empty; render at least one frame set")
        if any(len(fs) != len(cameras) for fs in clip):
            raise SourceError(f"fake array: every clip frame needs {len(cameras)} views")
        self.cameras = tuple(cameras)
        self.clip = clip
        self.period_ns = int(1e9 / fps)
        self.fps = fps
        self.synced = synced
        self.offsets = np.array([(clock_offset_ns or {}).get(c, 0) for c in self.cameras], np.int64)
        self.jitter_ns = jitter_ns
        self.drop_rate = drop_rate
        self.realtime = realtime
        self.size = size
        self.stalled = set(stalled)  # cameras that deliver nothing (a dead view), settable live
        # ... or from another process: the names in this file (read again when it changes)
        self.stalled_file = Path(stalled_file) if stalled_file else None
        self._stalled_stamp: tuple | None = None
        self.bounce = bool(bounce)
        self._rng = np.random.default_rng(seed)
        self._seq = 0
        self._t0: int | None = None
        self._open = False
        self._lock = threading.Lock()

    def open(self) -> None:
        self._open = True
        self._t0 = time.monotonic_ns()
        self._seq = 0

    def close(self) -> None:
        self._open = False

    def describe(self) -> list[CameraInfo]:
        return [CameraInfo(c, self.size[0], self.size[1], self.fps, device="fake", serial=f"FAKE{i:04d}")
                for i, c in enumerate(self.cameras)]

    def _read_stalled_file(self) -> None:
        """self.stalled from stalled_file when the file changed (one stat a frame set); no file: none."""
        try:
            st = self.stalled_file.stat()
            stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        except OSError:
            stamp = None
        if stamp == self._stalled_stamp:
            return
        self._stalled_stamp = stamp
        try:
            text = self.stalled_file.read_text() if stamp else ""
        except OSError:
            text = ""
        self.stalled = {line.strip() for line in text.splitlines() if line.strip()}

    def read(self, timeout_s: float = 1.0) -> FrameSet | None:
        with self._lock:
            if not self._open:
                raise SourceError("fake array: read() before open()")
            seq = self._seq
            due = self._t0 + seq * self.period_ns
            now = time.monotonic_ns()
            if self.realtime and due > now:
                if (due - now) / 1e9 > timeout_s:
                    time.sleep(timeout_s)
                    return None
                time.sleep((due - now) / 1e9)
            elif self.realtime and now - due > 2 * self.period_ns:
                # a slow reader: skip ahead like a camera whose buffer overflowed
                seq = (now - self._t0) // self.period_ns
                due = self._t0 + seq * self.period_ns
            self._seq = seq + 1
            if not self.realtime:
                due = max(due, time.monotonic_ns())
            if self.stalled_file is not None:
                self._read_stalled_file()
            views = self.clip[clip_frame(seq, len(self.clip), self.bounce)]
            frames, stamps = [], []
            for v, cam in enumerate(self.cameras):
                if cam in self.stalled or (self.drop_rate and self._rng.random() < self.drop_rate):
                    frames.append(None)
                    continue
                t = due if self.synced else due + int(self.offsets[v])
                if self.jitter_ns and not self.synced:
                    t += int(self._rng.normal(0, self.jitter_ns))
                img = views[v]
                # JPEG views stay encoded until the loop uses them, as an MJPEG camera's buffer
                frames.append(EncodedFrame(cam, bytes(img), t, seq) if isinstance(img, (bytes, bytearray, memoryview))
                              else Frame(cam, img, t, seq))
                stamps.append(t)
            if not stamps:
                return FrameSet(seq, due, self.cameras, tuple(frames), tuple(0 for _ in frames))
            ref = int(np.median(stamps))
            skew = tuple(0 if f is None else f.capture_ns - ref for f in frames)
            return FrameSet(seq, ref, self.cameras, tuple(frames), skew)
