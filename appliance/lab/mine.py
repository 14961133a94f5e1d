"""Mining a recording for the frame sets the model gets wrong, as the paper's operator picks them.

The daemon's own parts run over a recorded session (``pipeline.build``'s rig and detector, the
``Reconstructor`` and ``Tracker``), the detector on every view of every frame set, and each
frame set gets flags, each naming a view:

- ``disagree``: a tool's wrist or jaw tip in a view lies more than ``reproj_px`` from the
  projection of the keypoints the views triangulated together, which most of the other views
  (two at least) are within ``reproj_px`` of (where most are off, the 3D is at fault; the shaft
  point is left out: a view may put it anywhere along the shaft);
- ``missing``: a tool (or bean) that ``missing_views`` or more views see projects into a view,
  clear of its edge, where no detection of its class is near (for a bean, views that look at it
  from within ``bean_view_deg`` of the view's direction, the cups hiding beans from one side, and
  none by a tool's head, whose jaws may hide it);
- ``alone``: a confident detection that no reconstructed object explains (a phantom, or a
  tool the other views all miss);
- ``jump``: in one view a tracked tool's wrist or jaw tip spikes: its second difference over three
  consecutive frame sets exceeds ``jump_px`` (a keypoint ``jump_px`` / 2 off in one frame set)
  and three times the other views' median (a real fast move shows in every view);
- ``low_score``: a detection the model was unsure of: scoring from ``min_score`` up to the
  operating threshold (``detector.conf_threshold``), not a weaker second box on one above it,
  and for a bean where the other views place one (severity 0.25 to 0.5: a score alone is weaker
  evidence than the other views' 3D).

A flag's severity is 1 at its threshold and grows past it. A frame set's score is the sum over
its views of the view's worst severity (each at most 3); the worst ``keep`` are kept, at least
``min_gap`` frame sets apart, so that they spread over the session.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from appliance.config import ApplianceConfig
from appliance.errors import ApplianceError
from appliance.pipeline.build import build_detector, build_rig, build_source
from appliance.reconstruct.reconstructor import Reconstruction, Reconstructor
from appliance.reconstruct.track import Tracker
from appliance.skeleton import BEAN, CLASSES, GRASPER, JAW_A, JAW_B, SHAFT, WRIST

KINDS = ("disagree", "missing", "alone", "jump", "low_score")
MAX_SEVERITY = 3.0


@dataclass(frozen=True)
class MineSettings:
    """What makes a flag (module docstring); ``reproj_px`` 0 takes reconstruct.reject_threshold_px."""

    reproj_px: float = 0.0
    missing_views: int = 3
    jump_px: float = 16.0           # a spike of 8 px, the truth's misplaced keypoint (mine_truth.py)
    min_score: float = 0.1
    edge_px: float = 8.0
    bean_view_deg: float = 25.0
    keep: int = 20
    min_gap: int = 0                # 0: frame sets / (2 keep)


@dataclass(frozen=True)
class Flag:
    kind: str
    view: int
    cls: int
    severity: float
    detail: str

    def as_dict(self) -> dict:
        return {"kind": self.kind, "view": self.view, "class": CLASSES[self.cls],
                "severity": round(self.severity, 3), "detail": self.detail}


@dataclass
class MinedSet:
    """One frame set: where it is in the recording, its flags, and what pre-labelling needs."""

    index: int                      # 0-based position in the recording
    sync_index: int
    capture_ns: int
    present: list[bool]
    flags: list[Flag] = field(default_factory=list)
    detections: list[list] = field(default_factory=list)   # per view, above the operating threshold
    priors: dict = field(default_factory=dict)             # the tracker's, before this frame set

    @property
    def score(self) -> float:
        worst: dict[int, float] = {}
        for f in self.flags:
            worst[f.view] = max(worst.get(f.view, 0.0), min(f.severity, MAX_SEVERITY))
        return float(sum(worst.values()))

    def views(self) -> list[int]:
        return sorted({f.view for f in self.flags})


def _anchor(det) -> np.ndarray:
    kp = np.asarray(det.keypoints, float)
    return kp[WRIST] if det.cls == GRASPER else kp.mean(axis=0)


def head_error(proj: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(4,) distances of detected keypoints uv (4, 2) from projected ones, the jaws in the better
    of their two orders; NaN where either is unknown, and for the shaft point, which a view may
    place anywhere along the shaft."""
    d = np.linalg.norm(proj - uv, axis=-1)
    swapped = np.linalg.norm(proj[[JAW_B, JAW_A]] - uv[[JAW_A, JAW_B]], axis=-1)
    if np.nansum(swapped) < np.nansum(d[[JAW_A, JAW_B]]) and np.isfinite(swapped).all():
        d[[JAW_A, JAW_B]] = swapped
    d[SHAFT] = np.nan
    return d


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(iw, 0.0) * max(ih, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


class Miner:
    """Flags the frame sets of one session in order (``step``), then picks the worst (``pick``)."""

    def __init__(self, cfg: ApplianceConfig, settings: MineSettings = MineSettings(), rig=None):
        self.cfg, self.s = cfg, settings
        self.rig = rig or build_rig(cfg)
        self.reproj_px = settings.reproj_px or cfg.reconstruct.reject_threshold_px
        self.conf = cfg.detector.conf_threshold
        self.gate_px = 2 * cfg.reconstruct.association_threshold_px
        self.reconstruct = Reconstructor.from_config(self.rig, cfg)
        # every tool from the frame set it is born in: a confirmation delay (reconstruct.confirm_sets)
        # keeps phantoms off the displays, but mining judges the model's views, the first ones too
        self.tracker = Tracker.from_config(cfg.model_copy(update={
            "reconstruct": cfg.reconstruct.model_copy(update={"confirm_sets": 1})}))
        self.sets: list[MinedSet] = []
        self._history: dict[int, list[tuple[int, np.ndarray]]] = defaultdict(list)

    def detector(self):
        """The config's pose and head models on every whole frame at the pose model's own input
        size, keeping what scores from ``min_score``: the model's own mistakes, not the guided
        stage's trade of accuracy for speed (its windows, its smaller whole-frame input)."""
        d = self.cfg.detector
        det_cfg = self.cfg.model_copy(update={"detector": d.model_copy(update={
            "full_every": 1, "input": [], "conf_threshold": min(self.s.min_score, d.conf_threshold)})})
        return build_detector(det_cfg, None, self.rig)

    def step(self, fs, detections: list[list]) -> MinedSet:
        """Flag frame set ``fs`` (a drivers FrameSet) given every view's detections."""
        present = [f is not None for f in fs.frames]
        kept = [[d for d in (v or []) if d.score >= self.conf] for v in detections]
        priors = self.tracker.priors()
        rec = self.reconstruct(kept, priors)
        tracked = self.tracker.update(rec, fs.capture_ns / 1e9)
        m = MinedSet(len(self.sets), fs.sequence, fs.capture_ns, present, detections=kept, priors=priors)
        m.flags += self._disagree(rec)
        m.flags += self._missing(rec, kept, present)
        m.flags += self._alone(rec, kept)
        m.flags += self._low_scores(detections, kept, rec)
        self.sets.append(m)
        self._jumps(tracked, m)
        return m

    # -- the flags -----------------------------------------------------------------
    def _disagree(self, rec: Reconstruction) -> list[Flag]:
        """Views whose wrist or jaw tip lies off the 3D that most other views agree with (where
        most views are off, the 3D is at fault, not they)."""
        out = []
        thr = self.reproj_px
        for t, tool in enumerate(rec.tools):
            proj = self.rig.project(tool.keypoints_mm)                     # (V, 4, 2)
            err = np.stack([head_error(proj[v], tool.uv[v]) for v in range(len(self.rig))])   # (V, 4)
            for v in range(len(self.rig)):
                e = err[v]
                if not (np.isfinite(e) & (e > thr)).any():
                    continue
                k = int(np.nanargmax(e))
                others = np.delete(err[:, k], v)
                others = others[np.isfinite(others)]
                if (others <= thr).sum() < max(2, (len(others) + 1) // 2 + (len(others) % 2 == 0)):
                    continue
                out.append(Flag("disagree", v, GRASPER, float(e[k] / thr),
                                f"tool {t}: {('jaw_a', 'jaw_b', 'wrist', 'shaft')[k]} {e[k]:.1f} px from "
                                f"the 3D that {int((others <= thr).sum())} other views agree with"))
        return out

    def _in_view(self, uv: np.ndarray, v: int) -> bool:
        w, h = self.rig[v].size
        e = self.s.edge_px
        return bool(np.isfinite(uv).all() and e <= uv[0] < w - e and e <= uv[1] < h - e)

    def _near(self, dets: list, cls: int, uv: np.ndarray) -> bool:
        for d in dets:
            if d.cls != cls:
                continue
            x0, y0, x1, y1 = d.box
            if np.linalg.norm(_anchor(d) - uv) < self.gate_px or (x0 <= uv[0] <= x1 and y0 <= uv[1] <= y1):
                return True
        return False

    def _missing(self, rec: Reconstruction, kept: list[list], present: list[bool]) -> list[Flag]:
        """Views where a tool or bean that ``missing_views`` others see projects, with no detection
        near. A bean counts only the views looking at it from within ``bean_view_deg`` of the
        view's own direction: a cup or the tool hides a bean from one side, not from all."""
        out = []
        objects = [(GRASPER, t.keypoints_mm[WRIST], np.isfinite(t.uv[:, WRIST]).all(1) & t.used[WRIST])
                   for t in rec.tools]
        objects += [(BEAN, b.position_mm, b.used) for b in rec.beans]
        centers = self.rig.centers
        heads = [self.rig.project(t.keypoints_mm[[JAW_A, JAW_B, WRIST]]) for t in rec.tools]   # (V, 3, 2) each
        for cls, X, seen in objects:
            if seen.sum() < self.s.missing_views or not np.isfinite(X).all():
                continue
            proj = self.rig.project(X[None])[:, 0]
            rays = (X - centers) / np.linalg.norm(X - centers, axis=1, keepdims=True)
            for v in range(len(self.rig)):
                if not present[v] or seen[v] or not self._in_view(proj[v], v) or self._near(kept[v], cls, proj[v]):
                    continue
                if cls == BEAN and any(self._behind_head(h[v], proj[v]) for h in heads):
                    continue
                n = int(seen.sum()) if cls == GRASPER else \
                    int((seen & (rays @ rays[v] >= np.cos(np.radians(self.s.bean_view_deg)))).sum())
                if n < self.s.missing_views:
                    continue
                out.append(Flag("missing", v, cls, n / self.s.missing_views,
                                f"{CLASSES[cls]} that {n} views see, at ({proj[v][0]:.0f}, {proj[v][1]:.0f})"))
        return out

    def _behind_head(self, head_uv: np.ndarray, uv: np.ndarray) -> bool:
        """Whether ``uv`` (2,) is within the gate of the box around a tool's head (3, 2) in a view:
        a bean there may be in the jaws, hidden by them."""
        ok = np.isfinite(head_uv).all(axis=1)
        if not ok.any():
            return False
        lo, hi = head_uv[ok].min(axis=0) - self.gate_px / 2, head_uv[ok].max(axis=0) + self.gate_px / 2
        return bool((uv >= lo).all() and (uv <= hi).all())

    def _alone(self, rec: Reconstruction, kept: list[list]) -> list[Flag]:
        anchors = [t.keypoints_mm[WRIST] if np.isfinite(t.keypoints_mm[WRIST]).all()
                   else np.nanmean(t.keypoints_mm[:2], axis=0) for t in rec.tools]
        proj = {GRASPER: self.rig.project(np.array(anchors).reshape(-1, 3)),
                BEAN: self.rig.project(np.array([b.position_mm for b in rec.beans]).reshape(-1, 3))}
        out = []
        for v, dets in enumerate(kept):
            for d in dets:
                p = proj[d.cls][v]
                dist = np.linalg.norm(p - _anchor(d), axis=-1) if len(p) else np.array([np.inf])
                if not np.any(dist < self.gate_px):
                    out.append(Flag("alone", v, d.cls, float(d.score / self.conf),
                                    f"{CLASSES[d.cls]} scored {d.score:.2f} that no other view confirms"))
        return out

    def _low_scores(self, detections: list[list], kept: list[list], rec: Reconstruction) -> list[Flag]:
        """Detections under the operating threshold that are not a weaker second box on one above
        it (overlapping it, or its wrist or centre within the gate); a bean's only where a bean the
        other views place projects (weak bean candidates on a textured floor are no mistake)."""
        lo, hi = self.s.min_score, self.conf
        beans = self.rig.project(np.array([b.position_mm for b in rec.beans]).reshape(-1, 3))
        out = []
        for v, dets in enumerate(detections):
            for d in dets or []:
                if not lo <= d.score < hi:
                    continue
                if any(o.cls == d.cls and (_iou(o.box, d.box) > 0.3 or
                                           np.linalg.norm(_anchor(o) - _anchor(d)) < self.gate_px) for o in kept[v]):
                    continue
                if d.cls == BEAN and not (np.linalg.norm(beans[v] - _anchor(d), axis=-1) < self.gate_px / 2).any():
                    continue
                out.append(Flag("low_score", v, d.cls, 0.25 + 0.25 * (d.score - lo) / (hi - lo),
                                f"{CLASSES[d.cls]} scored {d.score:.2f}, under the threshold {hi:.2f}"))
        return out

    def _jumps(self, tracked: Reconstruction, m: MinedSet) -> None:
        """Second differences per view of each live track's keypoints; a spike flags the middle
        frame set (the previous one)."""
        live = set()
        for tool in tracked.tools:
            if tool.held:
                continue
            live.add(tool.track_id)
            h = self._history[tool.track_id]
            h.append((m.index, np.array(tool.uv, float)))
            del h[:-3]
            if len(h) < 3 or h[0][0] != m.index - 2 or h[1][0] != m.index - 1:
                continue
            a, b, c = (x[1] for x in h)
            sd = np.linalg.norm(a - 2 * b + c, axis=-1)                      # (V, 4)
            sd[:, SHAFT] = np.nan                                            # it slides along the shaft
            sd_v = np.nanmax(np.where(np.isfinite(sd), sd, -1), axis=1)     # (V,) worst keypoint
            for v in np.flatnonzero(sd_v > self.s.jump_px):
                others = np.delete(sd_v, v)
                others = others[others >= 0]
                typical = float(np.median(others)) if len(others) else 0.0
                if sd_v[v] > 3 * typical:
                    k = int(np.nanargmax(np.where(np.isfinite(sd[v]), sd[v], -1)))
                    self.sets[m.index - 1].flags.append(Flag(
                        "jump", int(v), GRASPER, float(sd_v[v] / self.s.jump_px),
                        f"track {tool.track_id}: {('jaw_a', 'jaw_b', 'wrist', 'shaft')[k]} spiked "
                        f"{sd_v[v]:.1f} px (other views {typical:.1f})"))
        for tid in [t for t in self._history if t not in live]:
            del self._history[tid]

    # -- picking -------------------------------------------------------------------
    def pick(self) -> list[MinedSet]:
        """The worst ``keep`` flagged frame sets, ``min_gap`` apart, in time order."""
        gap = self.s.min_gap or max(1, len(self.sets) // (2 * max(1, self.s.keep)))
        chosen: list[MinedSet] = []
        for m in sorted((m for m in self.sets if m.flags), key=lambda m: (-m.score, m.index)):
            if len(chosen) >= self.s.keep:
                break
            if all(abs(m.index - c.index) >= gap for c in chosen):
                chosen.append(m)
        return sorted(chosen, key=lambda m: m.index)

    def counts(self) -> dict:
        """Flags by kind and class, and flagged frame sets."""
        by = {k: {c: 0 for c in CLASSES} for k in KINDS}
        for m in self.sets:
            for f in m.flags:
                by[f.kind][CLASSES[f.cls]] += 1
        return {"frame_sets": len(self.sets), "flagged": sum(bool(m.flags) for m in self.sets), "flags": by}


def replay_config(cfg: ApplianceConfig, recording: Path) -> ApplianceConfig:
    """``cfg`` reading ``recording`` as fast as it decodes, once through. A head model the config
    names relative to a folder it no longer sits in (a session's replay.toml carries the pose
    model's path made absolute, not the head model's) is looked for beside the pose model."""
    src = cfg.source.model_copy(update={"type": "replay", "replay": cfg.source.replay.model_copy(
        update={"path": str(Path(recording).resolve()), "realtime": False, "loop": False})})
    d = cfg.detector
    if d.head_model and not cfg.resolve(d.head_model).exists():
        beside = cfg.resolve(d.model).parent / Path(d.head_model).name
        if beside.exists():
            d = d.model_copy(update={"head_model": str(beside)})
    return cfg.model_copy(update={"source": src, "detector": d})


def mine(cfg: ApplianceConfig, recording: Path, settings: MineSettings = MineSettings(),
         frames: int | None = None, progress=None) -> Miner:
    """Run the detector, reconstruction and tracker over ``recording`` and flag every frame set."""
    cfg = replay_config(cfg, recording)
    miner = Miner(cfg, settings)
    source, _ = build_source(cfg, realtime=False)
    if len(source.recording.cameras) != len(miner.rig):
        raise ApplianceError(f"{recording}: {len(source.recording.cameras)} cameras, the calibration has "
                             f"{len(miner.rig)}; mine with the config the session was recorded with")
    stage = miner.detector()
    source.open()
    try:
        for fs in source:
            stage.read(fs)
            miner.step(fs, stage.detect_frameset(fs))
            if progress and len(miner.sets) % 100 == 0:
                progress(f"mine: {len(miner.sets)} frame sets")
            if frames and len(miner.sets) >= frames:
                break
    finally:
        source.close()
    return miner
