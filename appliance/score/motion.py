"""Motion metrics of one tool tip path, and of two together (docs/scoring.md has the sources).

A path is the samples of one tool: times ``t_s`` (N,) and tip positions ``tip_mm`` (N, 3),
NaN where the tool was not seen (out of view, or held by the tracker through a dropout).
It is cut into *segments*: runs of seen samples no further apart than ``max_gap_s``. Nothing
is measured across a gap, so a tool that leaves the view and comes back elsewhere adds no
path length.

Each segment is resampled to a uniform clock (the median frame interval) and low-passed
forward and back (Butterworth, 2nd order, ``lowpass_hz``) before any length or derivative:
the tips' frame-to-frame noise would otherwise add path length at every frame a tool stands
still, and dominate speed and jerk.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, filtfilt

MIN_SAMPLES = 4          # a shorter segment is too short to differentiate: it adds no path


@dataclass(frozen=True)
class Segment:
    """One gap-free run of a tool's path on a uniform clock: t_s (M,), tip_mm (M, 3)
    filtered, axis (M, 3) unit shaft direction (NaN if unknown), speed_mm_s (M,)."""

    t_s: np.ndarray
    tip_mm: np.ndarray
    axis: np.ndarray
    speed_mm_s: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def path_mm(self, t0: float = -np.inf, t1: float = np.inf) -> float:
        """Path length between t0 and t1 (within the segment), mm."""
        m = (self.t_s >= t0) & (self.t_s <= t1)
        p = self.tip_mm[m]
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def frame_interval(t_s: np.ndarray) -> float:
    """The median interval between samples, s (1/30 if there are too few)."""
    dt = np.diff(np.asarray(t_s, float))
    dt = dt[dt > 0]
    return float(np.median(dt)) if len(dt) else 1 / 30


def runs(t_s: np.ndarray, seen: np.ndarray, max_gap_s: float, tip_mm: np.ndarray | None = None,
         max_speed_mm_s: float = np.inf) -> list[slice]:
    """Slices of consecutive seen samples no further apart than max_gap_s (and, given tip_mm,
    no faster than max_speed_mm_s from one to the next: a jump is two tools, not a movement)."""
    idx = np.flatnonzero(seen)
    if not len(idx):
        return []
    dt = np.diff(t_s[idx])
    cut = (np.diff(idx) != 1) | (dt > max_gap_s)
    if tip_mm is not None and np.isfinite(max_speed_mm_s):
        cut |= np.linalg.norm(np.diff(tip_mm[idx], axis=0), axis=1) > max_speed_mm_s * dt
    starts = idx[np.r_[True, cut]]
    ends = idx[np.r_[cut, True]] + 1
    return [slice(int(a), int(b)) for a, b in zip(starts, ends)]


def lowpass(x: np.ndarray, dt_s: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase Butterworth low-pass of x (M, D) sampled every dt_s; the cut-off is clipped
    below 0.45 of the sampling rate; a segment too short for the filter's padding passes as is."""
    nyq = 0.5 / dt_s
    wn = min(cutoff_hz, 0.9 * nyq) / nyq
    b, a = butter(2, wn)
    if len(x) <= 3 * max(len(a), len(b)):
        return x.copy()
    return filtfilt(b, a, x, axis=0)


def segments(t_s: np.ndarray, tip_mm: np.ndarray, axis: np.ndarray | None = None,
             max_gap_s: float = 0.25, cutoff_hz: float = 3.0, dt_s: float | None = None,
             max_speed_mm_s: float = np.inf) -> list[Segment]:
    """The gap-free segments of a path, resampled every dt_s (default the median interval)
    and low-passed."""
    t_s, tip_mm = np.asarray(t_s, float), np.asarray(tip_mm, float)
    axis = np.full_like(tip_mm, np.nan) if axis is None else np.asarray(axis, float)
    seen = np.isfinite(tip_mm).all(axis=1)
    dt = dt_s or (frame_interval(t_s[seen]) if seen.any() else 1 / 30)
    out = []
    for sl in runs(t_s, seen, max_gap_s, tip_mm, max_speed_mm_s):
        t, p, u = t_s[sl], tip_mm[sl], axis[sl]
        if len(t) < MIN_SAMPLES or t[-1] - t[0] < 2 * dt:
            continue
        n = int(round((t[-1] - t[0]) / dt)) + 1
        tu = np.linspace(t[0], t[-1], n)          # both ends kept: no step lost to rounding
        dtu = (t[-1] - t[0]) / (n - 1)
        pu = np.stack([np.interp(tu, t, p[:, k]) for k in range(3)], axis=1)
        pu = lowpass(pu, dtu, cutoff_hz)
        ok = np.isfinite(u).all(axis=1)
        if ok.sum() >= 2:
            uu = np.stack([np.interp(tu, t[ok], u[ok, k]) for k in range(3)], axis=1)
            uu /= np.linalg.norm(uu, axis=1, keepdims=True)
        else:
            uu = np.full_like(pu, np.nan)
        speed = np.linalg.norm(np.gradient(pu, dtu, axis=0), axis=1)
        out.append(Segment(tu, pu, uu, speed))
    return out


def path_length(segs: list[Segment]) -> float:
    """Path length PL = sum |p_{i+1} - p_i| within each segment, mm (Chmarra)."""
    return sum(s.path_mm() for s in segs)


def depth_path(segs: list[Segment]) -> float:
    """Path along the shaft axis, sum |dp . u|, mm (PerkTutor's DepthPerception; TrEndo)."""
    total = 0.0
    for s in segs:
        d = np.diff(s.tip_mm, axis=0)
        u = s.axis[:-1]
        ok = np.isfinite(u).all(axis=1)
        total += float(np.abs((d[ok] * u[ok]).sum(axis=1)).sum())
    return total


def idle_time(segs: list[Segment], speed_mm_s: float, min_s: float) -> float:
    """Time the tip moved slower than speed_mm_s, in spells of at least min_s, s."""
    total = 0.0
    for s in segs:
        dt = s.t_s[1] - s.t_s[0]
        slow = s.speed_mm_s < speed_mm_s
        for sl in runs(s.t_s, slow, 1.5 * dt):
            d = len(s.t_s[sl]) * dt
            if d >= min_s:
                total += d
    return total


def working_volume(segs: list[Segment]) -> float:
    """Volume of the axis-aligned box around every tip position, cm^3 (PerkTutor's BoundingBoxVolume)."""
    if not segs:
        return 0.0
    p = np.concatenate([s.tip_mm for s in segs])
    return float(np.prod(p.max(axis=0) - p.min(axis=0)) / 1000.0)


def normalised_jerk(seg: Segment, t0: float, t1: float) -> float | None:
    """Dimensionless jerk of the movement t0..t1 within ``seg``: T^5 / L^2 * integral |d3p/dt3|^2 dt,
    with T its duration and L its path length (Hogan & Sternad 2009's amplitude form, L the path).
    720 for a straight minimum-jerk movement; larger is less smooth. None if too short."""
    dt = seg.t_s[1] - seg.t_s[0]
    jerk = seg.tip_mm
    for _ in range(3):           # derivatives over the whole segment, then cut: no edge effects inside
        jerk = np.gradient(jerk, dt, axis=0)
    m = (seg.t_s >= t0) & (seg.t_s <= t1)
    T, L = t1 - t0, seg.path_mm(t0, t1)
    if m.sum() < 8 or L <= 1e-6 or T <= 0:
        return None
    j2 = (jerk[m] ** 2).sum(axis=1)
    return float(np.trapezoid(j2, dx=dt) * T ** 5 / L ** 2)


def containing(segs: list[Segment], t0: float, t1: float) -> Segment | None:
    """The segment that spans t0..t1 whole, if one does."""
    for s in segs:
        if s.t_s[0] <= t0 and t1 <= s.t_s[-1]:
            return s
    return None


def speed_on(segs: list[Segment], t_s: np.ndarray) -> np.ndarray:
    """The tip speed at times t_s (K,), NaN where no segment covers them."""
    out = np.full(len(t_s), np.nan)
    for s in segs:
        m = (t_s >= s.t_s[0]) & (t_s <= s.t_s[-1])
        out[m] = np.interp(t_s[m], s.t_s, s.speed_mm_s)
    return out


@dataclass(frozen=True)
class Bimanual:
    """Two tools over the time both were in view: Pearson r of their speeds (PerkTutor's
    BimanualDexterity after Hofstad 2013), time both moved (above the idle speed), and their
    shares of the summed path length (SurgTrac reports a dominant : non-dominant ratio)."""

    common_time_s: float
    speed_correlation: float | None
    simultaneous_motion_s: float
    path_share: tuple[float, float]
    path_difference_mm: float


def bimanual(a: list[Segment], b: list[Segment], dt_s: float, idle_speed_mm_s: float) -> Bimanual:
    pa, pb = path_length(a), path_length(b)
    share = (pa / (pa + pb), pb / (pa + pb)) if pa + pb > 0 else (0.0, 0.0)
    if not a or not b:
        return Bimanual(0.0, None, 0.0, share, pa - pb)
    t0 = max(min(s.t_s[0] for s in a), min(s.t_s[0] for s in b))
    t1 = min(max(s.t_s[-1] for s in a), max(s.t_s[-1] for s in b))
    grid = np.arange(t0, t1, dt_s) if t1 > t0 else np.zeros(0)
    va, vb = speed_on(a, grid), speed_on(b, grid)
    both = np.isfinite(va) & np.isfinite(vb)
    r = None
    if both.sum() >= 10 and va[both].std() > 0 and vb[both].std() > 0:
        r = float(np.corrcoef(va[both], vb[both])[0, 1])
    moving = both & (va > idle_speed_mm_s) & (vb > idle_speed_mm_s)
    return Bimanual(float(both.sum() * dt_s), r, float(moving.sum() * dt_s), share, pa - pb)
