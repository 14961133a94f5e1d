"""Frames to calibrate from: a recorded session, caliscope's folder, or plain video files.

Layouts of a directory, tried in this order:

- a recorded session (drivers.record: ``session.json`` + ``<camera>.avi`` +
  ``timestamps.csv``) or caliscope's (``cam_<N>.mp4`` + ``timestamps.csv`` with
  ``sync_index,cam_id,frame_time``): frames grouped by sync_index, a camera
  without a row at an index is a missing view (drivers.replay does the reading);
- caliscope's project root: its ``calibration/extrinsic`` folder is used;
- plain video files (``*.mp4 *.avi *.mkv *.mov``), one per camera named by the
  file's stem: frame k of every video is frame set k (they must be synchronised).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from appliance.errors import CalibrationError

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")


@dataclass(frozen=True)
class FrameSource:
    """A folder of synchronised videos. sets() yields (sync_index, [image (H, W, 3) or None] per camera)."""

    directory: Path
    names: tuple[str, ...]
    kind: str               # "session", "caliscope" or "videos"

    def sets(self, every: int = 1, max_sets: int = 0) -> Iterator[tuple[int, list[np.ndarray | None]]]:
        """Every `every`-th frame set (all of them: 1), at most max_sets (0 = no limit)."""
        stream = _replay(self.directory) if self.kind != "videos" else _videos(self.directory, self.names)
        taken = 0
        for k, (index, images) in enumerate(stream):
            if k % every:
                continue
            yield index, images
            taken += 1
            if max_sets and taken >= max_sets:
                return


def open_source(directory: str | Path) -> FrameSource:
    """The FrameSource of a directory (see the module docstring); CalibrationError if none fits."""
    d = Path(directory)
    if not d.is_dir():
        raise CalibrationError(f"{d}: not a directory; pass --videos DIR with one video per camera "
                               f"or a recorded session")
    if (d / "session.json").is_file() or (d / "timestamps.csv").is_file():
        from drivers.replay import load_recording
        from drivers.source import SourceError

        try:
            rec = load_recording(d)
        except SourceError as exc:
            raise CalibrationError(str(exc)) from None
        return FrameSource(d, tuple(rec.cameras), "session" if rec.kind == "easyvis" else "caliscope")
    if (d / "calibration" / "extrinsic" / "timestamps.csv").is_file():
        return open_source(d / "calibration" / "extrinsic")
    videos = sorted(p for p in d.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    if not videos:
        raise CalibrationError(f"{d}: no videos ({', '.join(VIDEO_SUFFIXES)}), session.json or "
                               f"timestamps.csv here; record the board with `appliance record` first")
    if len(videos) < 2:
        raise CalibrationError(f"{d}: only one video ({videos[0].name}); extrinsics need at least "
                               f"two cameras filming the board at the same time")
    return FrameSource(d, tuple(p.stem for p in videos), "videos")


def _replay(d: Path):
    from drivers.replay import ReplaySource
    from drivers.source import SourceError

    src = ReplaySource(d, realtime=False)
    try:
        src.open()
        for fs in src:
            yield fs.sequence, fs.images()
    except SourceError as exc:
        raise CalibrationError(str(exc)) from None
    finally:
        src.close()


def _videos(d: Path, names: tuple[str, ...]):
    files = {p.stem: p for p in d.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES}
    caps = [cv2.VideoCapture(str(files[n])) for n in names]
    try:
        for n, cap in zip(names, caps):
            if not cap.isOpened():
                raise CalibrationError(f"{files[n]}: cannot be opened as video (camera {n})")
        k = 0
        while True:
            images = []
            for cap in caps:
                ok, image = cap.read()
                images.append(image if ok else None)
            if all(im is None for im in images):
                return
            yield k, images
            k += 1
    finally:
        for cap in caps:
            cap.release()
