"""Detection guided by the tracker: the whole frame every N frame sets, windows between.

On 2 CPU cores one full-frame pass over 5 views costs more than the frame budget.
Between full passes (``detector.full_every``) only native-resolution windows of
``detector.window`` run, one per tracked grasper per view, centred where its 3D
keypoints from the last frame set project; all of them in one inference call.
A window is cheaper than a letterboxed frame (160x224 is 44% of 256x320) and sees
the grasper at full resolution, which is also what makes its keypoints precise.

Beans move only when carried: between full passes each view keeps the beans of
the last full pass, except inside the windows, where the window's beans replace
them. A full pass comes early when tracking weakens: no grasper tracked after
one was, a grasper found in fewer than two views' windows, or (staggered) graspers that
no tracked tool explains in two views' whole frames, agreeing on one 3D wrist: a second
tool came in.

``staggered``: instead of every view's full pass in one frame set, view v has its
full pass in frame sets k with (k + v) % full_every == 0 and windows otherwise, so
every frame set costs about the same (a full pass of all views is the latency p99
otherwise). Early full passes still cover every view.

Searching (staggered, 4 views or more): while nothing is tracked, half the views have
their whole frame each frame set, in turn, instead of every view (5 views: 2 or 3); once
two of them agree on a tool, every view's, as long as three views show it and until it is
tracked (a new tool waits reconstruct.confirm_sets frame sets from birth_views views).

``max_windows``: between full passes, at most this many windows per frame set,
shared round-robin by the tracked tools, each taking its views in turn from k; a
view with neither a window nor a full pass is neither decoded nor run. With 10
views the triangulation has views to spare, and the frame budget does not; a
second tool then costs views per tool, not frame time. ``read(fs)`` decodes what
the frame set's passes will read; ``detect_frameset(fs)`` runs them.

``pose_every`` (with a head model): between full passes the pose model's window runs in view
v only in frame sets k with (k + v) % pose_every == 0 (0: never). In the other views the head
model alone follows each tracked tool: its crop is placed where the tool's wrist and shaft
project from the last frame set, moved on by part of its last move (``follow_lead``), once
more where the head model then puts the wrist (if that is more than ``settle_px`` away), and
its wrist and jaw tips are that view's detection (the shaft point, the tracker's own, is not).
A 96x96 crop costs a fraction of a 160x224 window.
The head model says only weakly that a tool has gone (its heatmaps spread out: a crop whose
mean peak is below ``follow_min_peak`` gives no detection), so it also follows a tool only in
views where the pose model found it within ``full_every`` frame sets, never a held one; a tool
stays tracked only while the pose model finds it in ``min_views`` views within ``full_every``
frame sets; otherwise every view looks again.

``defer_full`` (staggered, with the head model following): a tracked frame set's staggered whole
frames are not run in ``detect_frameset`` but in ``observe``, once the frame set's pose is out;
the head model follows the tools in those views too, and what the whole frames find (beans,
confirmations, a tool coming in) counts from the next frame set. ``full_every`` gets one frame
set of grace for it. A search and a whole pass of every view run at once.
"""
from __future__ import annotations

import numpy as np

from appliance.config import Detector as DetectorConfig
from appliance.detect import follow as following
from appliance.detect.model import Detection, Detector
from appliance.detect.stage import model_counters
from appliance.detect.windows import dedupe_tools, head_centre, inside, to_frame
from appliance.geometry.rig import Rig
from appliance.skeleton import GRASPER, WRIST


class GuidedStage:
    """``detect_frameset(fs)`` -> V lists of Detection; ``observe(rec)`` after tracking."""

    def __init__(self, detector: Detector, rig: Rig, full_every: int, min_views: int = 2,
                 staggered: bool = False, max_windows: int = 0, pose_every: int = 1,
                 defer_full: bool = False, tuning: DetectorConfig | None = None, confirm_sets: int = 1):
        t = tuning or DetectorConfig()      # the follow and window tunables (config.Detector)
        # a new tool is published after this many frame sets in a row from birth_views views
        # (reconstruct.confirm_sets): a search's half of the views cannot give them (_tool_in_view)
        self.confirm_sets = int(confirm_sets)
        self.staggered = bool(staggered)
        self.pose_every = int(pose_every) if detector.head is not None else 1
        # the staggered whole frames run in observe(), after the pose is out (needs the head model
        # to follow the tools in those views meanwhile)
        self.defer_full = bool(defer_full) and self.staggered and self.pose_every != 1
        self._deferred: tuple[list, list[int]] | None = None   # (images, views) for observe()
        # defer_async: the deferred whole frames start on a worker thread (the other core) as soon
        # as they are deferred, beside the reconstruction, and observe() takes what they found:
        # (future, images, views)
        # (not with the refine pass: its windows would share the detector's window batch)
        self.defer_async = self.defer_full and t.defer_async and not detector.refine
        self._pending: tuple | None = None
        self._worker = None
        self.shaft_mm = t.shaft_point_mm
        self.followed = 0              # head-model-only detections made
        self.read_again = 0            # of their crops, those read a second time (settle_px)
        self.settle_px = t.follow_settle_px
        self.lead = t.follow_lead
        self.follow_min_peak = t.follow_min_peak
        self.max_windows = int(max_windows)   # 0: one per tracked tool in every view it is in
        self.views_skipped = 0
        # view -> (frame set, (n, 2) wrists) of the graspers no tracked tool explained in its whole frame
        self._unexplained: dict[int, tuple[int, np.ndarray]] = {}
        self.came_in_px = t.came_in_px
        self._coming = 0               # whole passes left for a tool nothing tracks yet; -1 spent
        self._plan: tuple | None = None  # (fs, *the passes): see _plan_for
        self._k = 0                    # frame sets seen: the stagger's phase
        self.detector = detector
        self.provider = detector.provider
        self.rig = rig
        self.full_every = int(full_every)
        self.min_views = int(min_views)
        self.gate = t.window_gate
        self.merge = t.window_merge
        self.full_passes = self.window_passes = self.search_passes = 0
        self._since_full: int | None = None       # None: no full pass yet
        self._force_full = True
        self._beans: list[list[Detection]] = [[] for _ in range(len(rig))]
        self._heads: list[np.ndarray] = []        # per tool (V, 2) window centres, NaN = not in view
        self._axes: list[np.ndarray] = []         # per tool (V, 2, 2) wrist and shaft px, NaN = unknown
        self._seen: list[np.ndarray] = []         # the same where the last frame set put them (no lead)
        self._confirmed: list[np.ndarray] = []    # per tool (V,) the last k a pose pass found it there
        self._sizes = np.array([c.size for c in rig.cameras], float)   # (V, 2) width, height

    @classmethod
    def from_config(cls, cfg: DetectorConfig, detector: Detector, rig: Rig, min_views: int,
                    confirm_sets: int = 1) -> GuidedStage:
        """The stage as ``[detector]`` sets it (``full_every`` > 1); ``min_views`` and
        ``confirm_sets`` from ``[reconstruct]``."""
        return cls(detector, rig, cfg.full_every, min_views, staggered=cfg.staggered,
                   max_windows=cfg.max_windows, pose_every=cfg.pose_every, defer_full=cfg.defer_full,
                   tuning=cfg, confirm_sets=confirm_sets)

    def counters(self) -> dict[str, int]:
        return model_counters(self.detector, {
            "full": self.full_passes, "windows": self.window_passes, "search": self.search_passes,
            "views_skipped": self.views_skipped, "followed": self.followed,
            "read_again": self.read_again})

    # -- the schedule ----------------------------------------------------------------------------
    def _searching(self) -> bool:
        """Nothing tracked since the last full pass (staggered, 4 views or more): the search for
        a tool looks at half the views a frame set, in turn (two views that see it triangulate it)."""
        return (self.staggered and len(self.rig) >= 4 and not self._heads and not self._force_full
                and self._since_full is not None and self._coming <= 0)

    def _due_full(self) -> bool:
        return (self._force_full or self._since_full is None or not self._heads
                or (not self.staggered and self._since_full + 1 >= self.full_every))

    def _plan_for(self, fs) -> tuple[bool, list[int], list[tuple[int, int]], list[tuple[int, int]], list[bool]]:
        """This frame set's passes, decided once: (a full pass of every view, the views with a
        staggered full pass, the pose model's windows and the head model's crops as
        (tool, view), which views are read at all)."""
        if self._plan is not None and self._plan[0] is fs:
            return self._plan[1:]
        V = len(self.rig)
        self._k += 1
        if self._searching():
            half = [v for v in range(V) if (self._k + v) % 2 == 0]
            plan = (False, half, [], [], [v in half for v in range(V)])
        elif self._due_full():
            plan = (True, [], [], [], [True] * V)
        else:
            full = [v for v in range(V) if (self._k + v) % self.full_every == 0] if self.staggered else []
            # per tool the views it projects into, in turn from k (each tool from its own offset,
            # so two tools do not skip the same views); the budget taken round-robin over tools
            later = self.defer_full       # the whole frame comes after the pose: follow there too
            cand = [sorted((v for v in range(V) if (later or v not in full) and np.isfinite(h[v]).all()),
                           key=lambda v, t=t: (v - self._k - t * V // 2) % V)
                    for t, h in enumerate(self._heads)]
            jobs = [(t, c[r]) for r in range(V) for t, c in enumerate(cand) if r < len(c)]
            follow = []
            if self.pose_every != 1:   # the head model alone where the pose model's turn is not
                follow = [(t, v) for t, v in jobs if not self._pose_turn(v)
                          and np.isfinite(self._axes[t][v]).all()
                          and self._k - self._confirmed[t][v] < self.full_every + later]
                jobs = [j for j in jobs if j not in follow]
            if self.max_windows:
                jobs = jobs[:self.max_windows]
            read = [v in full or any(v == w for _, w in jobs + follow) for v in range(V)]
            plan = (False, full, sorted(jobs), sorted(follow), read)
        self._plan = (fs, *plan)
        return plan

    def _pose_turn(self, v: int) -> bool:
        return self.pose_every > 0 and (self._k + v) % self.pose_every == 0

    def read(self, fs) -> list[np.ndarray | None]:
        """The images this frame set's passes will read, decoded; None for the views they skip."""
        *_, read = self._plan_for(fs)
        if getattr(fs, "frames", None) is None:      # a frame set of plain images (bench, eval)
            return [im if r else None for im, r in zip(fs.images(), read)]
        return fs.images(read)

    def detect_frameset(self, fs) -> list[list[Detection]]:
        images = self.read(fs)
        whole, full, jobs, follow, read = self._plan_for(fs)
        self._plan = None
        self._take_pending()            # one observe() did not take (none in the daemon's order)
        if whole:
            self._unexplained.clear()
            dets = self.detector.detect(images)
            self._beans = [[d for d in v if d.cls != GRASPER] for v in dets]
            self._since_full, self._force_full = 0, False
            self.full_passes += 1
            self._tool_in_view(not self._heads and self._in_view(dets, range(len(dets)), 3))
            return dets
        self._since_full += 1
        if self._heads:
            self.window_passes += 1
        else:
            self.search_passes += 1
        self.views_skipped += read.count(False)
        if self.defer_full and full and self._heads:   # searching needs its whole frames now
            frames = [im if v in full else None for v, im in enumerate(images)]
            if self.defer_async:
                if self._worker is None:
                    from concurrent.futures import ThreadPoolExecutor
                    self._worker = ThreadPoolExecutor(1, thread_name_prefix="deferred-whole")
                self._pending = (self._worker.submit(self.detector.detect, frames, heads=False), frames, full)
            else:
                self._deferred = (frames, full)
            full = []
        out = self._windows(images, full, jobs)
        for v, r in enumerate(read):      # a view not read keeps its beans, not its graspers
            if not r:
                out[v] = list(self._beans[v])
        placed, starts = self._place(images, follow) if follow else (None, None)
        if hasattr(self.detector, "refine_heads"):   # the graspers kept, in one head-model call
            # a followed wrist that landed within settle_px of where its crop was placed had
            # its crop where the second would be: only those that moved are read again
            again = following.moved(placed, starts, self.settle_px) if placed else [[] for _ in out]
            self.read_again += sum(map(len, again))
            both = [o + [placed[v][i] for i in a] for v, (o, a) in enumerate(zip(out, again))]
            self.detector.refine_heads(images, both)
            for v, (o, a) in enumerate(zip(out, again)):
                for i, d in zip(a, both[v][len(o):]):
                    placed[v][i] = d
            out = [b[:len(o)] for b, o in zip(both, out)]
        if placed:
            radius = self.merge * min(self.detector.window_hw)
            kept = following.kept(images, placed, starts, self.gate * min(self.detector.window_hw),
                                self.follow_min_peak)
            self.followed += sum(map(len, kept))
            for v, found in enumerate(kept):
                if found:    # where another tool's window found this one too, that detection wins
                    out[v] = dedupe_tools(out[v] + found, radius)
        if self.pose_every != 1 and self._heads:
            recent = [int((c > self._k - self.full_every - self.defer_full).sum()) for c in self._confirmed]
            if min(recent) < self.min_views:
                self._force_full = True
        return out

    def _place(self, images, follow: list[tuple[int, int]]) -> tuple[list[list[Detection]], list[list[np.ndarray]]]:
        """Per view the graspers of ``follow`` (tool, view) for the head model alone, where it finds
        them from where the last frame set's wrist and shaft project (follow.placed), and per view
        the wrists they started from."""
        out = following.placed(images, follow, self._axes)
        starts = [[d.keypoints[WRIST] for d in dets] for dets in out]
        self.detector.refine_heads(images, out)
        return out, starts

    def _windows(self, images, full: list[int], windows: list[tuple[int, int]]) -> list[list[Detection]]:
        """The ``windows`` (tool, view) around the tracked tools, and the whole frame in the views
        of ``full``."""
        jobs = [(t, v, float(self._heads[t][v, 0]), float(self._heads[t][v, 1]))
                for t, v in windows if images[v] is not None]
        found = self.detector.detect_windows(images, [(v, x, y) for _, v, x, y in jobs])
        wh, ww = self.detector.window_hw
        out: list[list[Detection]] = [[] if im is None else list(self._beans[v]) for v, im in enumerate(images)]
        seen = [0] * len(self._heads)
        if full:
            whole, seen = self._whole_frames(images, full)
            for v in full:
                if images[v] is not None:
                    out[v] = whole[v]
        for (t, v, cx, cy), (x0, y0, dets) in zip(jobs, found):
            fh, fw = images[v].shape[:2]
            # the grasper whose head is nearest where this tool's was (two tools' windows may
            # overlap), and near enough: a window that finds its tool elsewhere has lost it
            tools = [(np.hypot(*(head_centre(d) + (x0, y0) - (cx, cy))), i)
                     for i, d in enumerate(dets) if d.cls == GRASPER]
            if tools and min(tools)[0] <= self.gate * min(ww, wh):
                out[v].append(to_frame(dets[min(tools)[1]], x0, y0, ww, wh, fw, fh))
                seen[t] += 1
                self._confirmed[t][v] = self._k
            beans = [to_frame(d, x0, y0, ww, wh, fw, fh) for d in dets if d.cls != GRASPER]
            if beans:  # the window's beans replace the held ones inside it
                out[v] = [d for d in out[v] if d.cls == GRASPER or not inside(d, x0, y0, ww, wh)] + beans
        # one grasper found by two tools' windows (they overlap) is one grasper: keep the higher score
        radius = self.merge * min(ww, wh)
        for v in range(len(out)):
            out[v] = dedupe_tools(out[v], radius)
        if self.pose_every == 1 and any(n < self.min_views for n in seen):
            self._force_full = True
        return out

    def _take_pending(self) -> None:
        """What the worker's deferred whole frames found, counted where they would have run without
        defer_async (observe), compared with the heads that frame set was planned on."""
        if self._pending is not None:
            future, images, full = self._pending
            self._pending = None
            self._whole_frames(images, full, future.result())

    def _whole_frames(self, images, full: list[int],
                      whole: list[list[Detection]] | None = None) -> tuple[list[list[Detection]], list[int]]:
        """The whole frames of the views ``full``: their beans held from now on, the tracked tools
        they found confirmed there, graspers that no tracked tool explains noted (two views'
        agreeing bring a full pass: ``_came_in``). Returns the detections per view and per
        tracked tool in how many of these views it was found. ``whole``: their detections, if
        already run (defer_async)."""
        wh, ww = self.detector.window_hw
        seen = [0] * len(self._heads)
        added = False          # only new unexplained graspers can change what _came_in finds
        if whole is None:
            whole = self.detector.detect([im if v in full else None for v, im in enumerate(images)], heads=False)
        for v in full:
            if images[v] is None:
                continue
            self._beans[v] = [d for d in whole[v] if d.cls != GRASPER]
            near = np.zeros(len(whole[v]), bool)
            for t, head in enumerate(self._heads):  # the whole frame found this tool here
                if np.isfinite(head[v]).all():
                    close = np.array([d.cls == GRASPER and np.hypot(*(head_centre(d) - head[v]))
                                      <= self.gate * min(ww, wh) for d in whole[v]], bool)
                    seen[t] += bool(close.any())
                    if close.any():
                        self._confirmed[t][v] = self._k
                    near |= close
            new = [d.keypoints[WRIST] for d, n in zip(whole[v], near) if d.cls == GRASPER and not n]
            if new and self._heads:   # searching, everything is new: the reconstruction finds it
                self._unexplained[v] = (self._k, np.array(new, float))
                added = True
        if added and self._came_in():
            self._force_full = True
        if not self._heads:           # searching: two of these views agree on a tool, every view looks
            self._tool_in_view(self._in_view(whole, full, 2))
        return whole, seen

    def _tool_in_view(self, seen: bool) -> None:
        """``seen``: the whole frames just run show a tool that nothing tracks. With confirm_sets > 1
        every view's whole frame then runs each frame set, up to 2 x confirm_sets in a row, until it
        is tracked: a new tool is published only once reconstructed from birth_views views in
        confirm_sets frame sets in a row, and a search's half of the views (5 views: 3 and 2 in
        turn) never gave that, so a tool that came in was never published (issue 20). Spent, the
        search goes on until its whole frames show no tool (a tool the tracker will not take)."""
        if self.confirm_sets <= 1 or not seen:
            self._coming = 0
        elif self._coming == 0:
            self._coming = 2 * self.confirm_sets
        elif self._coming > 0:
            self._coming = self._coming - 1 or -1

    def _in_view(self, dets: list[list[Detection]], views, least: int) -> bool:
        """Graspers in ``least`` of ``views`` or more, two views' wrists triangulating to one point."""
        found = [(v, np.array([d.keypoints[WRIST] for d in dets[v] if d.cls == GRASPER], float).reshape(-1, 2))
                 for v in views if dets[v]]
        found = [(v, uv) for v, uv in found if len(uv)]
        return len(found) >= least and self.rig.two_views_meet(found, self.came_in_px)

    def _came_in(self) -> bool:
        """A tool came in: graspers that no tracked tool explains, in the whole frames of two
        views within one staggered round, whose wrists triangulate to one point (a false
        detection seldom agrees with another view's). One view cannot triangulate a new tool,
        so then every view looks."""
        return self.rig.two_views_meet([(v, uv) for v, (k, uv) in self._unexplained.items()
                                        if self._k - k < self.full_every], self.came_in_px)

    # -- where to look next ----------------------------------------------------------------------
    def observe(self, rec) -> None:
        """The deferred whole frames of this frame set (``defer_full``), then the next frame
        set's windows and crops placed from this one's (tracked) tools."""
        self._take_pending()
        if self._deferred is not None:
            images, full = self._deferred
            self._deferred = None
            self._whole_frames(images, full)   # compared with the heads this frame set was planned on
        heads, axes, seen, confirmed = [], [], [], []
        V = len(self.rig)
        for tool in rec.tools:
            X = tool.keypoints_mm[np.isfinite(tool.keypoints_mm).all(axis=1)]
            if len(X) == 0:
                continue
            uv = self.rig.project(X)                        # (V, n, 2)
            lo, hi = uv.min(axis=1), uv.max(axis=1)
            centre = (lo + hi) / 2                          # the head box's centre per view
            wh = self._sizes
            off = (centre < 0).any(axis=1) | (centre >= wh).any(axis=1)
            centre[off] = np.nan
            if any(self._same_tool(centre, h) for h in heads):
                continue
            heads.append(centre)
            seen.append(self._axis_px(tool, off))
            # a tool tracked before keeps its confirmations; a new one, or any after a whole
            # pass, was just found by the pose model
            old = [i for i, h in enumerate(self._heads) if self._same_tool(centre, h)]
            # its crops go where it is heading: follow_lead of its last move on (none where unknown)
            move = seen[-1] - self._seen[old[0]] if old else np.nan
            axes.append(np.where(np.isfinite(move), seen[-1] + self.lead * move, seen[-1]))
            fresh = not old or self._since_full == 0
            confirmed.append(np.full(V, self._k) if fresh else self._confirmed[old[0]].copy())
        if len(heads) < len(self._heads) or (self._heads and not heads):
            self._force_full = True                         # a tool was lost: look everywhere
        if heads:
            self._coming = 0
        self._heads, self._axes, self._seen, self._confirmed = heads, axes, seen, confirmed

    def _axis_px(self, tool, off: np.ndarray) -> np.ndarray:
        """(V, 2, 2) the tool's wrist and a point up its shaft in each view, NaN where unknown."""
        w, u = tool.keypoints_mm[WRIST], tool.shaft_dir
        out = np.full((len(self.rig), 2, 2), np.nan)
        # a held tool (no view found it) is looked for by the pose model, not followed
        if not tool.held and np.isfinite(w).all() and np.isfinite(u).all():
            out[:] = self.rig.project(np.stack([w, w - self.shaft_mm * u]))
            out[off] = np.nan
        return out

    def _same_tool(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Two tracked tools whose heads project within the merge radius in most common views
        are one tool tracked twice: one set of windows is enough."""
        both = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
        if not both.any():
            return False
        close = np.linalg.norm(a[both] - b[both], axis=1) <= self.merge * min(self.detector.window_hw)
        return close.mean() >= 0.5

