"""Measuring a source's sync: per-camera skew, drift, interval jitter, drops and split sets over a
window of frame sets, the figures the live stats, ``status`` and ``appliance doctor`` all show
(one function, so they cannot disagree), and the warnings when they pass the tolerance.
"""
from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from .source import FrameSet


@dataclass(frozen=True)
class CameraSync:
    """One camera's sync over a window of frame sets (ms; None where not measurable).

    skew_ms: median offset of its frames from their set's reference time (sets of >= 2 views).
    skew_p95_ms: 95th percentile of that offset's size.
    drift_ms: how far its skew moved across the window: median over the last third of the
      window less median over the first third (a free-running or separately triggered camera
      walks away; noise of single frames does not move a median).
    interval_ms / jitter_ms: median and standard deviation of the time from one of its frames
      to the next, per frame of its own sequence (a drop does not count as a long interval).
    dropped: frames of its own sequence that reached no frame set (the camera or driver
      dropped them, or the synchroniser took them out), since the meter started.
    split: within the window, sets it was missing from though its sequence has no gap there:
      its frame came, but in a set apart from the others' (software sync: further than the
      tolerance from them). Counted for sets at least half the views made, so that the one
      set apart, not the others, is named.
    """

    frames: int
    skew_ms: float | None
    skew_p95_ms: float | None
    drift_ms: float | None
    interval_ms: float | None
    jitter_ms: float | None
    dropped: int
    split: int = 0


@dataclass(frozen=True)
class SyncWarning:
    """What is over the tolerance: camera, kind (skew, skew_p95, drift, out_of_tolerance,
    slips) and a line for people."""

    camera: str
    kind: str
    text: str


@dataclass(frozen=True)
class SyncFigures:
    """Every camera's CameraSync, the worst skew, and what is over the tolerance (warnings)."""

    tolerance_ms: float
    span_s: float                     # capture time the window covers
    cameras: dict[str, CameraSync]
    counts: dict[str, dict[str, int]] = field(default_factory=dict)   # the source's own counters
    warnings: tuple[SyncWarning, ...] = ()

    @property
    def worst(self) -> str | None:
        """The camera whose median skew is furthest from 0 (None: no skew measured)."""
        med = {c: abs(v.skew_ms) for c, v in self.cameras.items() if v.skew_ms is not None}
        return max(med, key=med.get) if med else None

    @property
    def skew_ms(self) -> float | None:
        w = self.worst
        return None if w is None else self.cameras[w].skew_ms

    @property
    def skew_p95_ms(self) -> float | None:
        p = [v.skew_p95_ms for v in self.cameras.values() if v.skew_p95_ms is not None]
        return max(p) if p else None

    def to_dict(self) -> dict:
        """JSON-ready, rounded to the microsecond (the stats message and doctor's --json)."""
        def r(x):
            return None if x is None else round(x, 3)

        return {"tolerance_ms": r(self.tolerance_ms), "span_s": round(self.span_s, 2),
                "worst": self.worst, "skew_ms": r(self.skew_ms), "skew_p95_ms": r(self.skew_p95_ms),
                "cameras": {c: {k: (r(v) if isinstance(v, float) else v)
                                for k, v in dataclasses.asdict(s).items()}
                            for c, s in self.cameras.items()},
                "counts": {c: dict(v) for c, v in self.counts.items()},
                "warnings": [dataclasses.asdict(w) for w in self.warnings]}

    def line(self) -> str:
        """One line: ``skew_ms cam0=+0.12 cam1=-0.80 (worst cam1, p95 1.02, tolerance 8.0)``."""
        parts = [f"{c}={v.skew_ms:+.2f}" if v.skew_ms is not None else f"{c}=n/a"
                 for c, v in self.cameras.items()]
        tail = "" if self.worst is None else f" (worst {self.worst}, p95 {self.skew_p95_ms:.2f}"
        tail += f", tolerance {self.tolerance_ms:.1f})" if tail else ""
        return "skew_ms " + " ".join(parts) + tail


class SyncMeter:
    """Per-camera skew, drift, interval jitter and drops over the last ``window`` frame sets.

    The one place these figures are computed: the live stats (appliance/pipeline/stats.py) feed
    it every frame set the source delivers, ``appliance doctor`` the frame sets it reads, and
    both show ``figures()``. Works on any source's frame sets: skew from FrameSet.skew_ns,
    intervals and drops from each camera's Frame.sequence and capture_ns.

    cameras: the views. tolerance_ns: the sync tolerance the warnings compare with.
    """

    def __init__(self, cameras: Sequence[str], tolerance_ns: int, window: int = 300):
        self.cameras = tuple(cameras)
        self.tolerance_ns = int(tolerance_ns)
        self._skew = {c: deque(maxlen=window) for c in self.cameras}       # (capture_ns, skew_ns)
        self._interval = {c: deque(maxlen=window) for c in self.cameras}   # ns per frame step
        self._last: dict[str, tuple[int, int]] = {}                         # camera: (sequence, ns)
        self._dropped = {c: 0 for c in self.cameras}
        self._frames = {c: 0 for c in self.cameras}
        # since its last frame: sets it missed, and of those the ones at least half the views made
        self._absent = {c: [0, 0] for c in self.cameras}
        self._split = {c: deque(maxlen=window) for c in self.cameras}      # (capture_ns, n)
        self._t = deque(maxlen=window)                                      # set capture_ns
        self._marks: dict[tuple[str, str], tuple[int, int | None]] = {}    # a count last grew at

    # the source's counters that are warned of while they grew within the window
    COUNTED = {"out_of_tolerance": "frames out of the tolerance taken out of their set",
               "slips": "trigger pulses missed or gained (frames renumbered)"}

    def update(self, frameset: FrameSet) -> None:
        present = sum(f is not None for f in frameset.frames)
        if present == 0:
            return
        self._t.append(frameset.capture_ns)
        skews = frameset.skew_ns or (0,) * len(frameset.frames)
        for cam, f, skew in zip(frameset.cameras, frameset.frames, skews):
            if cam not in self._skew:
                continue
            if f is None:
                self._absent[cam][0] += 1
                self._absent[cam][1] += 2 * present >= len(frameset.frames)
                continue
            (absent, absent_from_main), self._absent[cam] = self._absent[cam], [0, 0]
            self._frames[cam] += 1
            if present >= 2:
                self._skew[cam].append((frameset.capture_ns, int(skew)))
            last = self._last.get(cam)
            self._last[cam] = (f.sequence, f.capture_ns)
            if last is None:
                continue
            step = f.sequence - last[0]
            if step < 1 or f.capture_ns <= last[1]:
                continue        # numbered afresh (a reopened camera), or a clock step: no drop
            self._dropped[cam] += step - 1
            self._interval[cam].append((f.capture_ns - last[1]) / step)
            # Missing from more sets than it dropped frames: it came in a set apart. Counted only
            # for sets the others made (a set split in two lacks every view on one side).
            split = min(absent - (step - 1), absent_from_main)
            if split > 0:
                self._split[cam].append((frameset.capture_ns, split))

    def figures(self, counts: Mapping[str, Mapping[str, int]] | None = None) -> SyncFigures:
        """The figures now. counts: the source's own counters per camera since start (e.g. the
        hardware sync's out_of_tolerance and slips), shown as they are; one in COUNTED is a
        warning while it grew within the window (between this call and one before)."""
        tol_ms = self.tolerance_ns / 1e6
        cams: dict[str, CameraSync] = {}
        warnings: list[SyncWarning] = []
        for c in self.cameras:
            sk = np.array(self._skew[c], dtype=np.int64).reshape(-1, 2)
            iv = np.array(self._interval[c], dtype=float)
            med = p95 = drift = None
            if len(sk):
                s = sk[:, 1] / 1e6
                med = float(np.median(s))
                p95 = float(np.percentile(np.abs(s), 95))
                third = len(s) // 3
                if third >= 3:
                    drift = float(np.median(s[-third:]) - np.median(s[:third]))
            split = sum(n for t, n in self._split[c] if self._t and t >= self._t[0])
            cams[c] = CameraSync(self._frames[c], med, p95, drift,
                                 float(np.median(iv)) / 1e6 if len(iv) else None,
                                 float(np.std(iv)) / 1e6 if len(iv) >= 2 else None,
                                 self._dropped[c], split)
            if split >= max(2, 0.01 * len(self._t)):
                warnings.append(SyncWarning(c, "split", f"{c}: {split} frames in {self.span_s():.0f} s came "
                                                        f"apart from their set, over the {tol_ms:.1f} ms "
                                                        f"tolerance"))
            if med is not None and abs(med) > tol_ms:
                warnings.append(SyncWarning(c, "skew", f"{c} skew {med:+.2f} ms is over the "
                                                       f"{tol_ms:.1f} ms tolerance"))
            elif p95 is not None and p95 > tol_ms:
                warnings.append(SyncWarning(c, "skew_p95", f"{c} skew p95 {p95:.2f} ms is over the "
                                                           f"{tol_ms:.1f} ms tolerance"))
            if drift is not None and abs(drift) > tol_ms:
                warnings.append(SyncWarning(c, "drift", f"{c} drifted {drift:+.2f} ms in {self.span_s():.0f} s, "
                                                        f"more than the {tol_ms:.1f} ms tolerance"))
        counts = {c: dict(v) for c, v in (counts or {}).items()}
        now = self._t[-1] if self._t else 0
        for c, v in counts.items():
            for key, what in self.COUNTED.items():
                seen, when = self._marks.get((c, key), (0, None))
                if v.get(key, 0) > seen:
                    seen, when = v[key], now
                self._marks[(c, key)] = (min(seen, v.get(key, 0)), when)
                if when is not None and self._t and when >= self._t[0]:
                    warnings.append(SyncWarning(c, key, f"{c}: {what} ({v.get(key, 0)} since start)"))
        return SyncFigures(tol_ms, self.span_s(), cams, counts, tuple(warnings))

    def span_s(self) -> float:
        return (self._t[-1] - self._t[0]) / 1e9 if len(self._t) >= 2 else 0.0


def sync_figures(framesets: Iterable[FrameSet], cameras: Sequence[str], tolerance_ns: int,
                 counts: Mapping[str, Mapping[str, int]] | None = None) -> SyncFigures:
    """SyncMeter's figures over these frame sets, all of them in one window."""
    sets = list(framesets)
    meter = SyncMeter(cameras, tolerance_ns, window=max(1, len(sets)))
    for fs in sets:
        meter.update(fs)
    return meter.figures(counts)
