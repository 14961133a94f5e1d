"""The camera-source protocol every driver implements, and the frame types it yields.

A source owns one or more cameras (a trocar array) and yields *frame sets*: one
slot per camera, each either a frame or ``None`` when that view is missing.
Timestamps are on the monotonic clock, in nanoseconds (``time.monotonic_ns``).
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

_decoders: ThreadPoolExecutor | None = None
_decoders_lock = threading.Lock()


def _decoder_pool() -> ThreadPoolExecutor:
    """One small pool for every frame set: OpenCV lets go of the GIL while it decodes a JPEG."""
    global _decoders
    with _decoders_lock:
        if _decoders is None:
            _decoders = ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1),
                                           thread_name_prefix="decode")
        return _decoders


class SourceError(RuntimeError):
    """A camera source failed; the message names the device and what to do."""


@dataclass(frozen=True)
class Frame:
    """One image from one camera.

    image: (H, W, 3) uint8 BGR.
    capture_ns: monotonic capture time of the exposure, ns.
    sequence: the camera's own frame counter (gaps mean dropped frames).
    """

    camera: str
    image: np.ndarray
    capture_ns: int
    sequence: int


class EncodedFrame(Frame):
    """A frame still in its camera's JPEG (MJPEG) encoding, decoded on first use of ``image``,
    in whichever thread uses it: a frame set dropped as stale is never decoded. ``image`` is
    None if the bytes do not decode (the detector then refuses that view, not the set)."""

    def __init__(self, camera: str, jpeg: bytes, capture_ns: int, sequence: int):
        for k, v in (("camera", camera), ("capture_ns", capture_ns), ("sequence", sequence),
                     ("jpeg", jpeg), ("_image", None), ("decoded", False)):
            object.__setattr__(self, k, v)

    @property
    def image(self) -> np.ndarray | None:
        if not self.decoded:  # once, even when the bytes are bad
            import cv2

            object.__setattr__(self, "_image", cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_COLOR))
            object.__setattr__(self, "decoded", True)
        return self._image

    def __repr__(self) -> str:
        return f"EncodedFrame({self.camera!r}, {len(self.jpeg)} B JPEG, {self.capture_ns}, {self.sequence})"


@dataclass(frozen=True)
class FrameSet:
    """Frames taken together, one slot per camera of the source (``None`` = missing view).

    capture_ns is the set's reference time (median of the present frames);
    skew_ns per camera is that frame's offset from it (0 for a missing view).
    """

    sequence: int
    capture_ns: int
    cameras: tuple[str, ...]
    frames: tuple[Frame | None, ...]
    skew_ns: tuple[int, ...] = field(default=())

    @property
    def missing(self) -> tuple[str, ...]:
        return tuple(c for c, f in zip(self.cameras, self.frames) if f is None)

    def images(self, read: Sequence[bool] | None = None) -> list[np.ndarray | None]:
        """The (H, W, 3) images, None for a missing view or one ``read`` leaves out. The MJPEG
        frames not yet decoded are decoded side by side (2 cores: 5 views 640x480 in 6.8 ms
        instead of 10.3)."""
        want = [f if f is not None and (read is None or read[i]) else None
                for i, f in enumerate(self.frames)]
        todo = [f for f in want if isinstance(f, EncodedFrame) and not f.decoded]
        if len(todo) > 1:
            for _ in _decoder_pool().map(lambda f: f.image, todo):
                pass
        return [None if f is None else f.image for f in want]


@dataclass(frozen=True)
class CameraInfo:
    """What a source says about one of its cameras."""

    name: str
    width: int
    height: int
    fps: float
    device: str = ""          # /dev/videoN, a file path, or "fake"
    serial: str = ""
    extra: dict = field(default_factory=dict)


@runtime_checkable
class CameraSource(Protocol):
    """open -> read() ... -> close. read() blocks until the next frame set or timeout.

    read() returns None on timeout (no frames at all) and raises SourceError on a
    fatal fault; a single camera's fault shows up as a missing view instead.
    Optional: ``sync_counts()`` -> {camera: {counter: n}}, a source's own sync counters
    since open (V4L2Source: the driver's drops, late frames, trigger slips), shown in the
    sync figures beside what the frame sets say.
    """

    def open(self) -> None: ...

    def read(self, timeout_s: float = 1.0) -> FrameSet | None: ...

    def close(self) -> None: ...

    def describe(self) -> Sequence[CameraInfo]: ...
