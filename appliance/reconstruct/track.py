"""Temporal smoothing and track ids for reconstructed tools and beans.

One-Euro filters (Casiez et al. 2012) smooth jitter at rest and follow fast
moves with little lag. A track that loses its detections is held at its last
pose for ``hold_ms`` (marked ``held``), then dropped. Ids are stable: a new
estimate takes the id of the nearest live track within a gate.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from appliance.reconstruct.reconstructor import BeanEstimate, Reconstruction, ToolEstimate
from appliance.skeleton import GRASPER, WRIST


class OneEuro:
    """One-Euro filter over arrays of any shape; NaN entries pass through unfiltered."""

    def __init__(self, min_cutoff_hz: float = 10.0, beta: float = 1.0, d_cutoff_hz: float = 1.0):
        self.min_cutoff, self.beta, self.d_cutoff = min_cutoff_hz, beta, d_cutoff_hz
        self.x = self.dx = None
        self.t = None

    @staticmethod
    def _alpha(cutoff, dt):
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def __call__(self, x: np.ndarray, t_s: float) -> np.ndarray:
        x = np.asarray(x, float)
        if self.x is None or self.t is None or t_s <= self.t:
            self.x, self.dx, self.t = x.copy(), np.zeros_like(x), t_s
            return x.copy()
        dt = t_s - self.t
        fresh = ~np.isfinite(self.x)
        prev = np.where(fresh, x, self.x)
        dx = (x - prev) / dt
        a_d = self._alpha(self.d_cutoff, dt)
        self.dx = np.where(np.isfinite(dx), a_d * dx + (1 - a_d) * np.where(np.isnan(self.dx), 0.0, self.dx), self.dx)
        cutoff = self.min_cutoff + self.beta * np.abs(self.dx)
        a = 1.0 / (1.0 + (1.0 / (2 * np.pi * cutoff)) / dt)
        out = np.where(np.isfinite(x), a * x + (1 - a) * prev, prev)
        self.x, self.t = out, t_s
        return out.copy()


@dataclasses.dataclass
class _Track:
    id: int
    last: object
    last_seen_s: float
    filt: OneEuro
    filt_dir: OneEuro | None = None
    hits: int = 0             # frame sets in a row it was seen in enough views, while tentative (id 0)


class Tracker:
    def __init__(self, smoothing: bool = True, min_cutoff_hz: float = 10.0, beta: float = 1.0,
                 hold_ms: float = 300.0, tool_gate_mm: float = 40.0, bean_gate_mm: float = 12.0,
                 birth_views: int = 3, bean_birth_views: int = 3, confirm_sets: int = 1):
        self.smoothing = smoothing
        # a tool no track claims starts one only with its wrist in this many views, a bean only
        # seen in this many: two rays always nearly meet, so a two-view point cannot be checked
        # (reconstruct.birth_views, bean_birth_views); it is held back until a third view confirms it
        self.birth_views = int(birth_views)
        self.bean_birth_views = int(bean_birth_views)
        # ... and is published once seen so in this many frame sets in a row (reconstruct.confirm_sets):
        # three views' false detections meet by chance now and then, but not frame after frame
        self.confirm_sets = max(1, int(confirm_sets))
        self.params = (min_cutoff_hz, beta)
        self.hold_s = hold_ms / 1000
        self.gates = (tool_gate_mm, bean_gate_mm)
        self.tools: list[_Track] = []
        self.beans: list[_Track] = []
        self._next = [1, 1]

    @classmethod
    def from_config(cls, cfg) -> Tracker:
        """From an ApplianceConfig's reconstruct section (smoothing, One-Euro, hold, birth views)."""
        r = cfg.reconstruct
        return cls(r.smoothing, r.one_euro_min_cutoff_hz, r.one_euro_beta, r.hold_ms,
                   birth_views=r.birth_views, bean_birth_views=r.bean_birth_views,
                   confirm_sets=r.confirm_sets)

    def _match(self, tracks, points, gate):
        """Greedy nearest assignment of points (N, 3) to tracks; -1 = new."""
        assign = [-1] * len(points)
        if not tracks or not len(points):
            return assign
        ref = np.array([self._anchor(t.last) for t in tracks])
        d = np.linalg.norm(points[:, None] - ref[None], axis=-1)
        d = np.where(np.isnan(d), np.inf, d)
        taken = set()
        for flat in np.argsort(d, axis=None):
            i, j = np.unravel_index(flat, d.shape)
            if d[i, j] > gate:
                break
            if assign[i] == -1 and j not in taken:
                assign[i] = j
                taken.add(j)
        return assign

    @staticmethod
    def _anchor(est):
        if isinstance(est, ToolEstimate):
            k = est.keypoints_mm
            return k[2] if np.isfinite(k[2]).all() else np.nanmean(k[:2], axis=0)
        return est.position_mm

    def priors(self) -> dict[int | str, np.ndarray]:
        """Live tracks' 3D anchors per class (0 graspers, 1 beans), for fast association, and
        "shaft": (T, 6) each tool's wrist and shaft direction, where both are known."""
        out: dict[int | str, np.ndarray] = {}
        for cls, tracks in ((0, self.tools), (1, self.beans)):
            pts = [self._anchor(t.last) for t in tracks]
            pts = [p for p in pts if np.isfinite(p).all()]
            out[cls] = np.array(pts).reshape(-1, 3)
        shafts = [np.concatenate([t.last.keypoints_mm[2], t.last.shaft_dir]) for t in self.tools]
        out["shaft"] = np.array([s for s in shafts if np.isfinite(s).all()]).reshape(-1, 6)
        return out

    def update(self, rec: Reconstruction, t_s: float) -> Reconstruction:
        tools = self._update(self.tools, list(rec.tools), t_s, 0)
        beans = self._update(self.beans, list(rec.beans), t_s, 1)
        return dataclasses.replace(rec, tools=tuple(tools), beans=tuple(beans))

    def _update(self, tracks, estimates, t_s, kind):
        pts = np.array([self._anchor(e) for e in estimates]).reshape(-1, 3)
        assign = self._match(tracks, pts, self.gates[kind])
        birth = self.birth_views if kind == GRASPER else self.bean_birth_views
        out, seen = [], set()
        for est, j in zip(estimates, assign):
            views = int(est.used[WRIST].sum() if kind == GRASPER else est.used.sum())
            if j == -1:
                if views < birth:
                    continue
                tr = _Track(0, est, t_s, OneEuro(*self.params),
                            OneEuro(*self.params) if kind == GRASPER else None)
                tracks.append(tr)
            else:
                tr = tracks[j]
            if not tr.id:               # tentative: seen in enough views frame set after frame set?
                if views < birth:
                    continue            # not confirmed, and dropped below
                tr.hits += 1
                if tr.hits >= self.confirm_sets:
                    tr.id = self._next[kind]
                    self._next[kind] += 1
            seen.add(id(tr))
            tr.last_seen_s = t_s
            est = self._smooth(tr, est, t_s) if self.smoothing else est
            est = dataclasses.replace(est, track_id=tr.id)
            tr.last = est
            if tr.id:
                out.append(est)
        keep = []
        for tr in tracks:
            if id(tr) in seen:
                keep.append(tr)
            elif tr.id and t_s - tr.last_seen_s <= self.hold_s:
                keep.append(tr)
                out.append(dataclasses.replace(tr.last, held=True))
        tracks[:] = keep
        return out

    def _smooth(self, tr: _Track, est, t_s):
        if isinstance(est, ToolEstimate):
            # jaw order is arbitrary per frame set: keep the track's order before filtering
            prev = tr.last.keypoints_mm
            k = est.keypoints_mm
            if np.nansum(np.linalg.norm(k[[1, 0]] - prev[:2], axis=1)) < np.nansum(
                    np.linalg.norm(k[:2] - prev[:2], axis=1)):
                est = dataclasses.replace(est, keypoints_mm=k[[1, 0, 2, 3]], used=est.used[[1, 0, 2, 3]],
                                          bpe_px=est.bpe_px[[1, 0, 2, 3]], uv=est.uv[:, [1, 0, 2, 3]])
            k = tr.filt(est.keypoints_mm, t_s)
            u = est.shaft_dir
            if np.isfinite(u).all():
                u = tr.filt_dir(u, t_s)
                u = u / np.linalg.norm(u)
            return dataclasses.replace(est, keypoints_mm=k, shaft_dir=u)
        assert isinstance(est, BeanEstimate)
        return dataclasses.replace(est, position_mm=tr.filt(est.position_mm, t_s))
