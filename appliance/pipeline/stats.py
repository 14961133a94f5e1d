"""Always-on loop statistics: per-stage timings (median, p99), counters, live BPE.

Cheap enough to keep on in production: fixed-size ring buffers, percentiles
computed once a second.
"""
from __future__ import annotations

import collections
import threading
import time

import numpy as np
from drivers.sync_meter import SyncMeter

# decode: JPEG (MJPEG) frames that reach the loop still encoded; 0 for sources that deliver pixels
STAGES = ("acquire", "decode", "detect", "reconstruct", "render", "publish")
# no frame set for this long: every view counts as gone (a V4L2 array with no camera open
# delivers nothing at all, not empty frame sets)
NO_FRAMES_S = 1.0
RATE_WINDOW_S = 2.0             # fps counts the frame sets processed over this


class Ring:
    def __init__(self, n: int = 600):
        self.buf = collections.deque(maxlen=n)

    def add(self, v: float) -> None:
        if v == v:  # not NaN
            self.buf.append(v)

    def summary(self) -> tuple[float, float]:
        if not self.buf:
            return float("nan"), float("nan")
        a = np.fromiter(self.buf, float)
        return float(np.median(a)), float(np.percentile(a, 99))


class LoopStats:
    """sync_tolerance_ns: what the sync figures (drivers.sync_meter.SyncMeter, the same as doctor's)
    compare with; sync_counts: the source's own per-camera counters (V4L2Source.sync_counts)."""

    def __init__(self, cameras: list[str], warmup: int = 10, sync_tolerance_ns: int = 16_666_666,
                 sync_counts=None, sync_window: int = 300):
        self.t0 = time.monotonic()
        self.lock = threading.Lock()
        self.stage = {s: Ring() for s in STAGES}
        self.latency = Ring()
        self.bpe = Ring(120)
        self.frames_in = self.processed = self.dropped = self.misses = self.published = 0
        self.views_missing = {c: 0 for c in cameras}
        self.cameras = tuple(cameras)
        self.empty = 0                  # frame sets with no view at all: not processed
        self.missing_now: tuple[str, ...] = self.cameras    # in the newest frame set
        self.last_arrival = 0.0         # monotonic s of the newest frame set, 0 before the first
        self.no_views_since = time.monotonic()   # since when no view came (None while views come)
        self.warmup = warmup
        self.level = 0
        self.unwatched = 0              # views not rendered since start: no display subscribed
        self.note = ""
        self._done: collections.deque[float] = collections.deque(maxlen=4096)   # when, for the rate
        self.fps = 0.0
        self.sync = SyncMeter(self.cameras, sync_tolerance_ns, window=sync_window)
        self.sync_counts = sync_counts

    def synced(self, frameset) -> None:
        """A frame set came from the source (each one, before any is dropped): skew, intervals, drops."""
        with self.lock:
            self.sync.update(frameset)

    def sync_figures(self):
        counts = self.sync_counts() if self.sync_counts is not None else None
        with self.lock:
            return self.sync.figures(counts)

    def time(self, stage: str, ms: float) -> None:
        if self.processed >= self.warmup:
            with self.lock:
                self.stage[stage].add(ms)

    def arrived(self, missing) -> None:
        """A frame set came in; ``missing``: the cameras it lacks (all of them: an empty set,
        counted apart and not processed)."""
        now = time.monotonic()
        with self.lock:
            missing = tuple(missing)
            if len(missing) >= len(self.cameras):
                self.empty += 1
                if self.no_views_since is None:
                    self.no_views_since = now
            else:
                self.frames_in += 1
                self.no_views_since = None
                self.last_arrival = now
            self.missing_now = missing
            for cam in missing:
                self.views_missing[cam] = self.views_missing.get(cam, 0) + 1

    def views_gone_s(self, now: float | None = None) -> float | None:
        """How long no view has come (empty frame sets, or none at all for NO_FRAMES_S); None
        while views come."""
        now = time.monotonic() if now is None else now
        with self.lock:
            if self.no_views_since is None and now - self.last_arrival > NO_FRAMES_S:
                self.no_views_since = self.last_arrival or now
                self.missing_now = self.cameras
            return None if self.no_views_since is None else now - self.no_views_since

    def drop(self) -> None:
        """A frame set was replaced unread (a stage was still busy with the one before)."""
        with self.lock:
            self.dropped += 1

    def frame_done(self, latency_ms: float, bpe_px: float, over_budget: bool) -> None:
        with self.lock:
            self.processed += 1
            self._done.append(time.monotonic())
            if self.processed > self.warmup:
                self.latency.add(latency_ms)
                self.misses += int(over_budget)
            self.bpe.add(bpe_px)

    def tick_rate(self) -> float:
        """Frame sets processed a second over the last RATE_WINDOW_S: a rate of now, not an
        average back to whenever it was last asked (0 a moment after every view is gone)."""
        now = time.monotonic()
        window = min(RATE_WINDOW_S, now - self.t0)
        with self.lock:
            n = sum(1 for t in self._done if t > now - window)
        self.fps = n / window if window > 0 else 0.0
        return self.fps

    def snapshot(self, box: str, provider: str = "") -> dict:
        with self.lock:
            def ms(r):
                m, p = r.summary()
                return {"median_ms": round(m, 2), "p99_ms": round(p, 2)}

            bpe = self.bpe.summary()[0]
        gone_s = self.views_gone_s()
        fps = self.tick_rate()
        sync = self.sync_figures().to_dict()
        with self.lock:
            return {"box": box, "uptime_s": round(time.monotonic() - self.t0, 1),
                    "frames_in": self.frames_in, "frames_processed": self.processed,
                    "frames_dropped": self.dropped, "deadline_misses": self.misses,
                    "degrade_level": self.level, "fps": round(fps, 2),
                    "latency": ms(self.latency), "stages": {s: ms(r) for s, r in self.stage.items()},
                    "bpe_px": None if bpe != bpe else round(bpe, 3),
                    "views_missing": dict(self.views_missing), "provider": provider, "note": self.note,
                    "frames_empty": self.empty, "views_unwatched": self.unwatched,
                    "views_now": len(self.cameras) - len(self.missing_now),
                    "missing_now": list(self.missing_now),
                    "no_views_s": None if gone_s is None else round(gone_s, 1), "sync": sync}

    def line(self, snap: dict) -> str:
        st = " ".join(f"{k}={v['median_ms']:.1f}/{v['p99_ms']:.1f}" for k, v in snap["stages"].items())
        bpe = "-" if snap["bpe_px"] is None else f"{snap['bpe_px']:.2f}px"
        miss = sum(snap["views_missing"].values())
        if snap.get("no_views_s") is not None:
            return (f"  NO VIEWS for {snap['no_views_s']:.0f} s (cameras {', '.join(snap['missing_now'])}) | "
                    f"in {snap['frames_in']} done {snap['frames_processed']} empty {snap.get('frames_empty', 0)}")
        passes = snap.get("detector_passes") or {}
        guided = (f" (full {passes.get('full', 0)} windows {passes['windows']})"
                  if passes.get("windows") else "")
        return (f"{snap['fps']:5.1f} fps | in {snap['frames_in']} done {snap['frames_processed']}{guided} "
                f"dropped {snap['frames_dropped']} late {snap['deadline_misses']} L{snap['degrade_level']} | "
                f"latency {snap['latency']['median_ms']:.1f}/{snap['latency']['p99_ms']:.1f} ms | "
                f"ms med/p99 {st} | BPE {bpe} | missing views {miss}{sync_text(snap.get('sync'))}")


def sync_text(sync: dict | None) -> str:
    """`` | skew med/p95 0.42/1.10 ms (cam3)``, and `` SYNC: <first warning> (+N)`` while one is
    over the tolerance."""
    if not sync or sync.get("skew_ms") is None:
        return ""
    out = f" | skew med/p95 {abs(sync['skew_ms']):.2f}/{sync['skew_p95_ms']:.2f} ms ({sync['worst']})"
    warns = sync.get("warnings") or []
    if warns:
        out += f" SYNC: {warns[0]['text']}" + (f" (+{len(warns) - 1})" if len(warns) > 1 else "")
    return out


class Degrader:
    """Raise the degrade level after 3 frames over budget in a row; lower it after
    60 frames in a row under 60 % of the budget."""

    def __init__(self, budget_ms: float, max_level: int = 3):
        self.budget = budget_ms
        self.max_level = max_level
        self.level = 0
        self._over = self._under = 0

    def update(self, frame_ms: float) -> int:
        if frame_ms > self.budget:
            self._over, self._under = self._over + 1, 0
            if self._over >= 3 and self.level < self.max_level:
                self.level, self._over = self.level + 1, 0
        else:
            self._over = 0
            self._under = self._under + 1 if frame_ms < 0.6 * self.budget else 0
            if self._under >= 60 and self.level > 0:
                self.level, self._under = self.level - 1, 0
        return self.level
