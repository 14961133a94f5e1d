"""Reconstruct: per-view detections -> 3D graspers and beans (paper Sec. III-B).

1. Associate detections across views per class by geometric consistency: a
   hypothesis is a detection pair from two views, triangulated; other views
   join with the detection nearest its projection (not by list order).
2. Graspers: the detector does not order the two jaw tips; choose per view
   the assignment with the least reprojection error (exhaustive over views).
3. Triangulate every keypoint with confidence weights and view rejection; the
   shaft direction by eq. 1-2 (or through the tool's trocar port, where the
   config gives the ports: the port whose line the views' shaft points fit,
   a tracked tool's own unless another fits more views); the jaw opening angle
   at the wrist.

Detections are duck-typed: ``.cls``, ``.score``, ``.box`` (4,), ``.keypoints``
(K, 2) image px, ``.kpt_conf`` (K,). Classes: 0 grasper, 1 bean.
"""
from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np

from appliance.reconstruct.jaws import fit_jaws, start
from appliance.reconstruct.plausible import WorkingVolume, working_volume
from appliance.reconstruct.ports import Ports
from appliance.geometry.rig import Rig
from appliance.geometry.triangulate import dlt, orient_shaft, project, shaft_direction, triangulate_robust
from appliance.skeleton import BEAN, GRASPER, JAW_A, JAW_B, SHAFT, WRIST



@dataclass(frozen=True)
class ToolEstimate:
    """keypoints_mm (4, 3) NaN = not solved; used (4, V) bool; bpe_px (4,);
    shaft_dir (3,) unit shaft -> wrist (NaN if unknown); jaw_angle_deg."""

    keypoints_mm: np.ndarray
    used: np.ndarray
    bpe_px: np.ndarray
    shaft_dir: np.ndarray
    jaw_angle_deg: float
    uv: np.ndarray            # (V, 4, 2) the detections used, jaw order resolved
    track_id: int = -1
    held: bool = False
    port_mm: np.ndarray = dataclasses.field(default_factory=lambda: np.full(3, np.nan))  # (3,) port used, or NaN


@dataclass(frozen=True)
class BeanEstimate:
    position_mm: np.ndarray   # (3,)
    used: np.ndarray          # (V,) bool
    bpe_px: float
    track_id: int = -1
    held: bool = False        # the tracker's last position of a bean it lost (track.py's hold_ms)


@dataclass(frozen=True)
class Reconstruction:
    tools: tuple[ToolEstimate, ...]
    beans: tuple[BeanEstimate, ...]
    bpe_px: float             # BPE_PD over every reconstructed point of this frame set
    bpe_count: int


def _anchors(dets: list, cls: int) -> np.ndarray:
    """(C, 2) the points that identify C detections of one class across views: the wrist for
    a grasper (the jaws are unordered), the centre for a bean."""
    if not dets:
        return np.zeros((0, 2))
    kp = np.array([d.keypoints for d in dets], float)    # (C, K, 2)
    return kp[:, WRIST] if cls == GRASPER else kp.mean(axis=1)


def oriented(u: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Sign an eq. 1-2 axis u (3,) to point shaft -> wrist, from the tool's keypoints X (4, 3)."""
    if np.isfinite(X[SHAFT]).all() and np.isfinite(X[WRIST]).all():
        return orient_shaft(u, X[WRIST], X[SHAFT])
    if np.isfinite(X[WRIST]).all() and np.isfinite(u).all():
        return u if u[2] < 0 else -u  # the shaft comes from above: u points down into the box
    return u


class Reconstructor:
    def __init__(self, rig: Rig, reject_threshold_px: float = 8.0, min_views: int = 2,
                 association_threshold_px: float = 15.0, kpt_conf_threshold: float = 0.3,
                 ports=(), port_max_deg: float = 30.0, jaw_length_mm: float = 0.0,
                 max_opening_deg: float = 90.0, volume: WorkingVolume | None = None):
        self.rig = rig
        self.volume = volume                    # nothing outside it is reconstructed (plausible.py)
        self.implausible = 0                    # tools and beans left out for lying outside it
        self.jaw_length_mm = jaw_length_mm      # > 0: fit the jaw model (jaws.py), else DLT per tip
        self.max_opening_deg = max_opening_deg
        self.ports = np.asarray(ports, float).reshape(-1, 3)
        self.port_max_deg = port_max_deg
        self.P = rig.P
        self.reject_px = reject_threshold_px
        self.through = Ports(self.ports, port_max_deg, reject_threshold_px, self.P)
        self.min_views = min_views
        self.assoc_px = association_threshold_px
        self.kpt_conf = kpt_conf_threshold
        self.exhaustive_jaw_views = 5      # other views tried in every combination (2^5)
        self.tool_merge_mm = 12.0          # two graspers' wrists are not this close (see _tools)

    @classmethod
    def from_config(cls, rig: Rig, cfg) -> Reconstructor:
        """From an ApplianceConfig (its reconstruct section and the detector's keypoint threshold)."""
        r = cfg.reconstruct
        return cls(rig, r.reject_threshold_px, r.min_views, r.association_threshold_px,
                   cfg.detector.kpt_conf_threshold, r.ports, r.port_max_deg, r.jaw_length_mm,
                   r.max_opening_deg, working_volume(rig, r))

    # ---------------------------------------------------------------- association
    def associate(self, detections: list[list], cls: int,
                  priors: np.ndarray | None = None) -> list[dict[int, object]]:
        """Groups of detections of one class, each {view: detection}, one per view.

        Every pair of free detections in two views is a hypothesis: triangulated
        (all at once), projected into the other views, where the nearest free
        detection within ``association_threshold_px`` joins. The hypothesis with
        the most views (then the least mean error) becomes a group; repeat.
        """
        V = len(self.rig)
        pool = [[d for d in (detections[v] or []) if d.cls == cls] for v in range(V)]
        und = [self.rig[v].undistort(_anchors(p, cls)) for v, p in enumerate(pool)]
        free = [np.ones(len(p), bool) for p in pool]
        groups = []
        if priors is not None and len(priors):
            groups += self._associate_priors(pool, und, free, np.asarray(priors, float))
        hi, hj, di, dj = [], [], [], []
        for i, j in itertools.combinations(range(V), 2):
            if free[i].any() and free[j].any():
                ii, jj = np.meshgrid(np.nonzero(free[i])[0], np.nonzero(free[j])[0], indexing="ij")
                hi += [i] * ii.size
                hj += [j] * ii.size
                di.append(ii.ravel())
                dj.append(jj.ravel())
        if not hi:
            return groups
        hi, hj = np.array(hi), np.array(hj)
        di, dj = np.concatenate(di), np.concatenate(dj)
        H = len(hi)
        uv = np.full((V, H, 2), np.nan)
        for v in range(V):
            m = hi == v
            uv[v, m] = und[v][di[m]]
            m = hj == v
            uv[v, m] = und[v][dj[m]]
        offset = np.concatenate([[0], np.cumsum([len(p) for p in pool])])[:-1]
        # every pair triangulated once; the greedy loop below only re-matches
        X = dlt(self.P, uv, iterations=1)
        proj = project(self.P, X)  # (V, H, 2)
        pair_err = np.fmax(np.linalg.norm(proj - uv, axis=-1), 0.0).max(axis=0)  # fmax: NaN (unseen) -> 0
        pair_ok = np.isfinite(X[:, 0]) & (pair_err < self.assoc_px)
        while True:
            flat = np.concatenate(free)
            ok_pair = pair_ok & flat[offset[hi] + di] & flat[offset[hj] + dj]
            if not ok_pair.any():
                break
            members = np.full((V, H), -1)
            members[hi, np.arange(H)] = di
            members[hj, np.arange(H)] = dj
            count = np.where(ok_pair, 2, 0)
            cost = np.where(ok_pair, pair_err * 2, np.inf)
            for v in range(V):
                cand = np.nonzero(free[v])[0]
                if not len(cand):
                    continue
                d = np.linalg.norm(proj[v][:, None, :] - und[v][cand][None], axis=-1)  # (H, C)
                k = np.argmin(d, axis=1)
                dk = d[np.arange(H), k]
                join = ok_pair & (hi != v) & (hj != v) & (dk < self.assoc_px)
                members[v] = np.where(join, cand[k], members[v])
                count += join
                cost = cost + np.where(join, dk, 0.0)
            if not (count >= 2).any():
                break
            best = np.lexsort((cost / np.maximum(count, 1), -count))[0]
            group = {v: pool[v][m] for v, m in enumerate(members[:, best]) if m >= 0}
            for v, m in enumerate(members[:, best]):
                if m >= 0:
                    free[v][m] = False
            groups.append(group)
        return groups

    def _associate_priors(self, pool, und, free, priors: np.ndarray) -> list[dict[int, object]]:
        """Fast path: last frame's 3D objects (M, 3) projected into each view claim the
        nearest free detection within the gate; a prior seen in two views is a group."""
        V = len(self.rig)
        proj = project(self.P, priors)  # (V, M, 2) undistorted px
        members = np.full((V, len(priors)), -1)
        for v in range(V):
            if not len(pool[v]):
                continue
            d = np.linalg.norm(proj[v][:, None, :] - und[v][None], axis=-1)  # (M, C)
            d = np.where(np.isnan(d), np.inf, d).ravel()
            close = np.flatnonzero(d <= 2 * self.assoc_px)
            for flat in close[np.argsort(d[close], kind="stable")].tolist():   # nearest first
                m, c = divmod(flat, len(pool[v]))
                if members[v, m] < 0 and free[v][c]:
                    members[v, m] = c
                    free[v][c] = False
        groups = []
        for m in range(len(priors)):
            views = np.nonzero(members[:, m] >= 0)[0]
            if len(views) >= 2:
                groups.append({int(v): pool[v][members[v, m]] for v in views})
            else:
                for v in views:  # not enough: give the detection back to the search
                    free[v][members[v, m]] = True
        return groups

    # ---------------------------------------------------------------- graspers
    def _resolve_jaws(self, uv: np.ndarray) -> np.ndarray:
        """(V, 4, 2) -> same with jaws swapped per view where that fits the others better.

        Every assignment of the first 6 views is tried (32 combinations for the other 5,
        one batched DLT); each further view (10 views: 512 combinations otherwise) then
        takes the assignment that fits those 6 better. On the 10-view clip with 2 px oracle
        noise this chose what the exhaustive search chose for 79 of 79 tools, in 3.4 ms
        instead of 13.4 ms per tool."""
        V = uv.shape[0]
        views = [v for v in range(V) if np.all(np.isfinite(uv[v, :2]))]
        if len(views) < 2:
            return uv
        und = self.rig.undistort(uv[:, :2].reshape(V, 2, 2))  # (V, 2, 2)
        core, extra = views[:1 + self.exhaustive_jaw_views], views[1 + self.exhaustive_jaw_views:]
        combos = np.array(list(itertools.product((0, 1), repeat=len(core) - 1)), bool)  # (C, R)
        swap = dict(zip(core[1:], combos[np.argmin(self._jaw_cost(und, core, combos))]))
        if extra:
            fixed = np.array([swap[v] for v in core[1:]], bool)
            for v in extra:
                pair = np.array([np.append(fixed, False), np.append(fixed, True)])
                swap[v] = bool(np.argmin(self._jaw_cost(und, core + [v], pair)))
        out = uv.copy()
        for v, sw in swap.items():
            if sw:
                out[v, [0, 1]] = uv[v, [1, 0]]
        return out

    def _jaw_cost(self, und: np.ndarray, views: list[int], combos: np.ndarray) -> np.ndarray:
        """Robust reprojection cost (C,) of jaw assignments combos (C, R): True swaps view rest[r]."""
        V, C = und.shape[0], len(combos)
        a = np.full((V, C, 2), np.nan)
        b = np.full((V, C, 2), np.nan)
        a[views[0]], b[views[0]] = und[views[0], 0], und[views[0], 1]
        for r, v in enumerate(views[1:]):
            sw = combos[:, r][:, None]
            a[v] = np.where(sw, und[v, 1], und[v, 0])
            b[v] = np.where(sw, und[v, 0], und[v, 1])
        both = np.concatenate([a, b], axis=1)  # (V, 2C, 2)
        X = dlt(self.P, both, iterations=1)
        err = np.linalg.norm(project(self.P, X) - both, axis=-1)  # (V, 2C)
        err = np.where(np.isnan(err), 1e3, err)
        total = np.minimum(err, 3 * self.reject_px).sum(axis=0)  # robust to one bad view
        return total[:C] + total[C:]

    def _tool(self, group: dict[int, object], shafts: np.ndarray | None = None) -> ToolEstimate:
        V = len(self.rig)
        uv = np.full((V, 4, 2), np.nan)
        w = np.zeros((V, 4))
        for v, d in group.items():
            conf = np.asarray(d.kpt_conf, float)
            ok = conf >= self.kpt_conf
            uv[v][ok] = np.asarray(d.keypoints, float)[ok]
            w[v] = np.where(ok, conf, 0.0)
        uv = self._resolve_jaws(uv)
        # re-attach weights after the jaw swap (both jaws are usually equally confident)
        for v in range(V):
            if np.isfinite(uv[v, :2]).all():
                w[v, :2] = w[v, :2].mean()
        und = self.rig.undistort(uv)  # (V, 4, 2)
        tri = triangulate_robust(self.P, und, np.where(w > 0, w, np.nan), self.reject_px, self.min_views)
        X = tri.X
        err = np.linalg.norm(self.rig.project(X) - uv, axis=-1)  # distorted px, (V, 4)
        ok = tri.used & np.isfinite(err)
        bpe = np.array([err[ok[:, k], k].mean() if ok[:, k].any() else np.nan for k in range(4)])
        # eq. 1-2: planes through each camera and its wrist-shaft image line
        sv = [v for v in range(V) if np.isfinite(uv[v, WRIST]).all() and np.isfinite(uv[v, SHAFT]).all()]
        u = np.full(3, np.nan)
        if len(sv) >= 2:
            rays = np.stack([self.rig[v].ray(uv[v, [WRIST, SHAFT]]) for v in sv])   # (n, 2, 3)
            rw, ra = rays[:, 0], rays[:, 1]
            u = oriented(shaft_direction(rw, ra, np.array([min(w[v, WRIST], w[v, SHAFT]) for v in sv])), X)
        u, port = self.through.shaft(X[WRIST], u, und, w, shafts)
        used = tri.used.copy()
        fit = None
        if self.jaw_length_mm > 0:
            init = start(X[WRIST], u, X[:2]) if np.isfinite(u).all() else None
            fit = fit_jaws(self.P, und[:, :2], w[:, 0], X[WRIST], u, self.jaw_length_mm,
                           self.max_opening_deg, 3 * self.reject_px, init)
        if fit is not None:
            X = X.copy()
            X[:2] = fit.tips_mm
            uv[fit.swap, :2] = uv[fit.swap][:, [1, 0]]
            err = np.linalg.norm(self.rig.project(X) - uv, axis=-1)
            used[:, :2] = np.isfinite(err[:, :2]) & (err[:, :2] <= self.reject_px) & (w[:, :2] > 0)
            ok = used & np.isfinite(err)
            bpe[:2] = [err[ok[:, k], k].mean() if ok[:, k].any() else np.nan for k in range(2)]
            ang = fit.opening_deg
        elif np.isfinite(X[[JAW_A, JAW_B, WRIST]]).all():
            da, db = X[JAW_A] - X[WRIST], X[JAW_B] - X[WRIST]
            c = da @ db / (np.linalg.norm(da) * np.linalg.norm(db))
            ang = float(np.degrees(np.arccos(np.clip(c, -1, 1))))
        else:
            ang = np.nan
        return ToolEstimate(X, used.T.copy(), bpe, u, ang, uv, port_mm=port)

    def _tools(self, groups: list[dict[int, object]], shafts: np.ndarray) -> list[ToolEstimate]:
        """One estimate per group; then groups whose wrists land within ``tool_merge_mm`` are one
        tool split by association (its wrist detections several px apart across 10 views; the
        leftover views, or a second box the model put on it, made a phantom tool) and are solved
        together, keeping the higher-scoring detection of a view both have."""
        tools = [self._tool(g, shafts) for g in groups]
        merged = True
        while merged and len(groups) > 1:
            merged = False
            for i, j in itertools.combinations(range(len(groups)), 2):
                wi, wj = tools[i].keypoints_mm[WRIST], tools[j].keypoints_mm[WRIST]
                if np.isfinite(wi).all() and np.isfinite(wj).all() and np.linalg.norm(wi - wj) <= self.tool_merge_mm:
                    both = {**groups[j], **groups[i]}
                    for v in groups[i].keys() & groups[j].keys():
                        both[v] = max(groups[i][v], groups[j][v], key=lambda d: d.score)
                    groups[i] = both
                    tools[i] = self._tool(groups[i], shafts)
                    del groups[j], tools[j]
                    merged = True
                    break
        return tools

    def _beans(self, groups: list[dict[int, object]]) -> list[BeanEstimate]:
        """All bean groups triangulated in one call (they are independent points)."""
        if not groups:
            return []
        V, N = len(self.rig), len(groups)
        uv = np.full((V, N, 2), np.nan)
        w = np.full((V, N), np.nan)
        for n, group in enumerate(groups):
            views = list(group)
            uv[views, n] = _anchors([group[v] for v in views], BEAN)
            w[views, n] = [float(group[v].score) for v in views]
        tri = triangulate_robust(self.P, self.rig.undistort(uv), w, self.reject_px, self.min_views)
        err = np.linalg.norm(self.rig.project(tri.X) - uv, axis=-1)  # (V, N)
        out = []
        for n in range(N):
            used = tri.used[:, n]
            out.append(BeanEstimate(tri.X[n], used, float(err[used, n].mean()) if used.any() else float("nan")))
        return out

    def __call__(self, detections: list[list], priors: dict[int, np.ndarray] | None = None) -> Reconstruction:
        """detections: per view (V lists; None or [] for a missing view). priors:
        per class, last frame's 3D anchors (M, 3) (wrists, bean centres) to match first; "shaft":
        (T, 6) tracked wrists and their shaft directions, for a tool whose shaft too few views saw."""
        priors = priors or {}
        shafts = np.asarray(priors.get("shaft", np.empty((0, 6))), float).reshape(-1, 6)
        if len(detections) != len(self.rig):
            raise ValueError(f"{len(detections)} views of detections for a rig of {len(self.rig)}")
        tools = tuple(t for t in self._tools(self.associate(detections, GRASPER, priors.get(GRASPER)), shafts)
                      if np.isfinite(t.keypoints_mm[WRIST]).all() or np.isfinite(t.keypoints_mm[:2]).all())
        beans = tuple(b for b in self._beans(self.associate(detections, BEAN, priors.get(BEAN)))
                      if np.isfinite(b.position_mm).all())
        if self.volume is not None:
            n = len(tools) + len(beans)
            tools = tuple(t for t in tools if self.volume.holds(t.keypoints_mm))
            beans = tuple(b for b in beans if self.volume.holds(b.position_mm))
            self.implausible += n - len(tools) - len(beans)
        sums, count = 0.0, 0
        for t in tools:
            for k in range(4):
                if np.isfinite(t.bpe_px[k]):
                    n = int(t.used[k].sum())
                    sums += t.bpe_px[k] * n
                    count += n
        for b in beans:
            if np.isfinite(b.bpe_px):
                n = int(b.used.sum())
                sums += b.bpe_px * n
                count += n
        return Reconstruction(tools, beans, sums / count if count else float("nan"), count)
