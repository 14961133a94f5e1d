"""Grouping per-camera frame streams into frame sets: software (by timestamp) and hardware (by trigger count).

Both synchronisers take frames one at a time with ``push(frame)`` in each
camera's own capture order, and give back the frame sets that are complete or
can no longer be completed. A view that does not arrive in time is delivered as
``None``; a set is never held back waiting for a camera that is gone. Sets come
out in capture order.

The clock is the data itself: a pending set is given up on when some camera has
delivered a frame ``max_wait_ns`` (software) or ``max_lag`` triggers (hardware)
later than it. ``poll(now_ns)`` applies the same limit against a wall clock
(``time.monotonic_ns``) for when every camera stalls; ``flush()`` ends a stream.
"""
from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from .source import Frame, FrameSet


def make_frameset(sequence: int, cameras: Sequence[str], frames: Sequence[Frame | None]) -> FrameSet:
    """A FrameSet with its reference time (median of present capture_ns) and per-view skew_ns.

    frames: one per camera, ``None`` for a missing view (skew 0). With no frame
    present at all capture_ns is 0.
    """
    present = [f.capture_ns for f in frames if f is not None]
    # Median, not mean: one late camera should not drag the reference towards itself.
    ref = int(np.median(np.array(present, dtype=np.int64))) if present else 0
    skew = tuple(0 if f is None else f.capture_ns - ref for f in frames)
    return FrameSet(sequence=sequence, capture_ns=ref, cameras=tuple(cameras),
                    frames=tuple(frames), skew_ns=skew)


class SkewMeter:
    """Running per-camera skew: the median of each camera's skew_ns over the last `window` sets.

    Only sets where the camera was present count. ``median_ns()`` gives
    ``{camera: ns}`` (absent cameras not listed); ``worst_ns()`` the largest
    absolute median, the number to compare with a sync tolerance.
    """

    def __init__(self, cameras: Sequence[str], window: int = 101):
        self.cameras = tuple(cameras)
        self._values = {c: deque(maxlen=window) for c in self.cameras}

    def update(self, frameset: FrameSet) -> None:
        for cam, frame, skew in zip(frameset.cameras, frameset.frames, frameset.skew_ns):
            if frame is not None and cam in self._values:
                self._values[cam].append(skew)

    def median_ns(self) -> dict[str, int]:
        return {c: int(np.median(np.array(v, dtype=np.int64))) for c, v in self._values.items() if v}

    def worst_ns(self) -> int:
        med = self.median_ns()
        return max((abs(v) for v in med.values()), default=0)

    def report(self) -> str:
        """One line for a log or STATUS=: ``skew_ms cam0=+0.12 cam1=-0.80``."""
        med = self.median_ns()
        parts = [f"{c}={med[c] / 1e6:+.2f}" if c in med else f"{c}=n/a" for c in self.cameras]
        return "skew_ms " + " ".join(parts)


@dataclass
class SyncStats:
    """Counters of a synchroniser. missing/late are per camera; sets/incomplete totals."""

    sets: int = 0
    incomplete: int = 0
    missing: dict[str, int] = field(default_factory=dict)
    late: dict[str, int] = field(default_factory=dict)   # frames that came after their set had gone
    # hardware: frames further than the tolerance from their set's other views (taken out of it)
    out_of_tolerance: dict[str, int] = field(default_factory=dict)
    slips: dict[str, int] = field(default_factory=dict)  # hardware: renumberings by whole pulses

    def count(self, frameset: FrameSet) -> None:
        self.sets += 1
        gone = frameset.missing
        if gone:
            self.incomplete += 1
        for cam in gone:
            self.missing[cam] = self.missing.get(cam, 0) + 1


class _Synchroniser:
    """What both modes share: camera list, stats, skew meter, output bookkeeping."""

    def __init__(self, cameras: Sequence[str], skew_window: int):
        if not cameras:
            raise ValueError("a synchroniser needs at least one camera")
        if len(set(cameras)) != len(cameras):
            raise ValueError(f"camera names must be unique, got {list(cameras)}")
        self.cameras = tuple(cameras)
        self._index = {c: i for i, c in enumerate(self.cameras)}
        self.stats = SyncStats(missing={c: 0 for c in cameras}, late={c: 0 for c in cameras},
                               out_of_tolerance={c: 0 for c in cameras}, slips={c: 0 for c in cameras})
        self.skew = SkewMeter(self.cameras, skew_window)

    def _slot(self, frame: Frame) -> int:
        try:
            return self._index[frame.camera]
        except KeyError:
            raise ValueError(f"frame from unknown camera {frame.camera!r}; "
                             f"this synchroniser has {list(self.cameras)}") from None

    def _emit(self, frameset: FrameSet) -> FrameSet:
        self.stats.count(frameset)
        self.skew.update(frameset)
        return frameset

    def push_many(self, frames: Iterable[Frame]) -> list[FrameSet]:
        out: list[FrameSet] = []
        for f in frames:
            out.extend(self.push(f))
        return out

    def push(self, frame: Frame) -> list[FrameSet]:  # pragma: no cover - overridden
        raise NotImplementedError


class SoftwareSync(_Synchroniser):
    """Groups frames whose capture_ns fall within `tolerance_ns` of the earliest waiting frame.

    cameras: the views, in frame-set order.
    tolerance_ns: the widest spread of capture times inside one set; half a
      frame period is a good value (16_666_666 at 30 fps).
    max_wait_ns: how far (in capture time) the stream may run ahead of a set
      before the set is given up on and delivered with its absent views as None.
      Default 4 * tolerance_ns.
    FrameSet.sequence counts the sets delivered, from 0.
    """

    def __init__(self, cameras: Sequence[str], tolerance_ns: int,
                 max_wait_ns: int | None = None, skew_window: int = 101):
        super().__init__(cameras, skew_window)
        if tolerance_ns <= 0:
            raise ValueError(f"tolerance_ns must be > 0, got {tolerance_ns}")
        self.tolerance_ns = int(tolerance_ns)
        self.max_wait_ns = int(max_wait_ns if max_wait_ns is not None else 4 * tolerance_ns)
        self._queues: list[deque[Frame]] = [deque() for _ in self.cameras]
        self._latest_ns: int | None = None     # newest capture time seen from any camera
        self._emitted_until_ns: int | None = None   # window end of the last set delivered
        self._next_sequence = 0

    def push(self, frame: Frame) -> list[FrameSet]:
        i = self._slot(frame)
        if self._emitted_until_ns is not None and frame.capture_ns <= self._emitted_until_ns:
            # Its set has already gone out; inserting it now would reorder the stream.
            self.stats.late[frame.camera] += 1
            return []
        self._queues[i].append(frame)
        if self._latest_ns is None or frame.capture_ns > self._latest_ns:
            self._latest_ns = frame.capture_ns
        return self._drain(self._latest_ns, final=False)

    def poll(self, now_ns: int) -> list[FrameSet]:
        """Deliver the sets that have waited longer than max_wait_ns by the wall clock now_ns."""
        return self._drain(now_ns, final=False)

    def flush(self) -> list[FrameSet]:
        """Deliver everything still waiting (end of stream)."""
        return self._drain(None, final=True)

    def _drain(self, clock_ns: int | None, final: bool) -> list[FrameSet]:
        out: list[FrameSet] = []
        while True:
            heads = [q[0].capture_ns for q in self._queues if q]
            if not heads:
                return out
            t0 = min(heads)
            window_end = t0 + self.tolerance_ns
            taken: list[Frame | None] = []
            undecided = False
            for q in self._queues:
                if q and q[0].capture_ns <= window_end:
                    taken.append(q[0])
                elif q:
                    taken.append(None)      # this camera's next frame is later: it missed this set
                else:
                    taken.append(None)
                    undecided = True        # its frame for this set may still be on the way
            if undecided and not final:
                if clock_ns is None or clock_ns - t0 < self.max_wait_ns:
                    return out
            for q, f in zip(self._queues, taken):
                if f is not None:
                    q.popleft()
            self._emitted_until_ns = window_end
            out.append(self._emit(make_frameset(self._next_sequence, self.cameras, taken)))
            self._next_sequence += 1


class HardwareSync(_Synchroniser):
    """Groups frames by Frame.sequence: with a hardware trigger, frames of one pulse share it.

    The capture side must number frames by trigger pulse on every camera (e.g.
    the V4L2 buffer sequence, which restarts at STREAMON, with the trigger
    started after every camera streams). FrameSet.sequence is that number.
    max_lag: how many pulses the stream may run ahead of a set before it is
      delivered with its absent views as None.
    max_wait_ns: the same limit by the wall clock, for ``poll(now_ns)``; the
      time is counted from the set's first frame's capture_ns.
    tolerance_ns: frames of one pulse must lie within this of the set's reference time (the
      median of its views). One further off is taken out of the set (delivered as None; counted
      in stats.out_of_tolerance): it was not exposed with the others. None: no check.
    period_ns: the trigger period. With it, a frame off by a whole number k of periods (within
      the tolerance) means the camera missed (k > 0) or gained pulses: from then on its frames
      are renumbered by k (stats.slips) and this one goes to the set it belongs to. Needs three
      views in the set, so that the median says which camera is off.
    """

    def __init__(self, cameras: Sequence[str], max_lag: int = 2,
                 max_wait_ns: int = 200_000_000, skew_window: int = 101,
                 tolerance_ns: int | None = None, period_ns: int | None = None):
        super().__init__(cameras, skew_window)
        if max_lag < 1:
            raise ValueError(f"max_lag must be >= 1, got {max_lag}")
        if tolerance_ns is not None and tolerance_ns <= 0:
            raise ValueError(f"tolerance_ns must be > 0, got {tolerance_ns}")
        self.max_lag = int(max_lag)
        self.max_wait_ns = int(max_wait_ns)
        self.tolerance_ns = None if tolerance_ns is None else int(tolerance_ns)
        self.period_ns = None if not period_ns else int(period_ns)
        self.offsets = {c: 0 for c in self.cameras}      # pulses added to each camera's sequence
        self._pending: dict[int, list[Frame | None]] = {}
        self._first_ns: dict[int, int] = {}
        self._latest_seq: int | None = None
        self._emitted_seq: int | None = None

    def reset_camera(self, camera: str) -> None:
        """Forget a camera's renumbering (it was reopened and numbered afresh)."""
        self.offsets[camera] = 0

    def push(self, frame: Frame) -> list[FrameSet]:
        self._slot(frame)
        if self.offsets[frame.camera]:
            frame = dataclasses.replace(frame, sequence=frame.sequence + self.offsets[frame.camera])
        if not self._insert(frame):
            return []
        return self._drain(lambda s: self._latest_seq - s >= self.max_lag)

    def _insert(self, frame: Frame) -> bool:
        seq = frame.sequence
        if self._emitted_seq is not None and seq <= self._emitted_seq:
            self.stats.late[frame.camera] += 1
            return False
        slots = self._pending.setdefault(seq, [None] * len(self.cameras))
        self._first_ns.setdefault(seq, frame.capture_ns)
        self._first_ns[seq] = min(self._first_ns[seq], frame.capture_ns)
        if slots[self._index[frame.camera]] is not None:
            self.stats.late[frame.camera] += 1      # two frames for one pulse: keep the first
            return False
        slots[self._index[frame.camera]] = frame
        if self._latest_seq is None or seq > self._latest_seq:
            self._latest_seq = seq
        return True

    def _renumber_pending(self, slot: int, k: int, extra: list[Frame]) -> None:
        """Move camera ``slot``'s frames (``extra`` and those already waiting) k pulses on."""
        frames = list(extra)
        for s in sorted(self._pending):
            f = self._pending[s][slot]
            if f is not None:
                self._pending[s][slot] = None
                frames.append(f)
                if all(x is None for x in self._pending[s]):
                    del self._pending[s]
                    del self._first_ns[s]
        for f in frames:
            self._insert(dataclasses.replace(f, sequence=f.sequence + k))   # at or before a set gone: late

    def _within_tolerance(self, seq: int, slots: list[Frame | None]) -> list[Frame | None]:
        """The set's views with those not exposed with the others taken out (and a slipped
        camera's frame moved to its own pulse, its numbering corrected)."""
        if self.tolerance_ns is None:
            return slots
        present = [f for f in slots if f is not None]
        if len(present) < 2:
            return slots
        ref = int(np.median(np.array([f.capture_ns for f in present], dtype=np.int64)))
        out = list(slots)
        for i, f in enumerate(slots):
            if f is None or abs(f.capture_ns - ref) <= self.tolerance_ns:
                continue
            off = f.capture_ns - ref
            k = round(off / self.period_ns) if self.period_ns else 0
            if len(present) >= 3 and k and abs(off - k * self.period_ns) <= self.tolerance_ns:
                self.offsets[f.camera] += k
                self.stats.slips[f.camera] += 1
                out[i] = None
                self._renumber_pending(i, k, [f])
                continue
            if len(present) >= 3:
                out[i] = None       # with two views the median cannot say which one is off
            self.stats.out_of_tolerance[f.camera] += 1
        return out

    def poll(self, now_ns: int) -> list[FrameSet]:
        return self._drain(lambda s: now_ns - self._first_ns[s] >= self.max_wait_ns)

    def flush(self) -> list[FrameSet]:
        return self._drain(lambda s: True)

    def _drain(self, give_up) -> list[FrameSet]:
        out: list[FrameSet] = []
        while self._pending:
            seq = min(self._pending)
            slots = self._pending[seq]
            if any(f is None for f in slots) and not give_up(seq):
                break       # sets go out in order: a later complete set waits for this one
            del self._pending[seq]
            del self._first_ns[seq]
            self._emitted_seq = seq
            slots = self._within_tolerance(seq, slots)
            out.append(self._emit(make_frameset(seq, self.cameras, slots)))
        return out
