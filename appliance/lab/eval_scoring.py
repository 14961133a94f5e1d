"""Scoring against the simulator's truth: a session run through the real pipeline on the
simulated bean drop, its events and path lengths compared with what the simulator did.

The fake array's clip is rendered for the whole session (``seconds`` at ``fps``) and every
frame set goes through ``Pipeline.step`` in order (detect, reconstruct, track, score), each
stamped with the time a camera at ``fps`` would have given it: the comparison is then
frame-exact, whatever this machine's speed. Truth:

- events: ``BeanDrop.events`` (sim/motion.py), the times the simulator starts and stops
  carrying each bean; a session starts at clip time 1.0 s (``render_clip``'s first frame);
- path length: the true jaw tips' midpoint, summed over the consecutive frame sets in which
  the session had the tool (what it measured, measured right), and over those in which its
  jaw tips are inside at least two views' images (``visible``): the difference is what the
  tracker did not follow (a tool coming into view is followed once its wrist is in
  ``reconstruct.birth_views`` views).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from appliance.config import ApplianceConfig
from appliance.pipeline.loop import Pipeline
from appliance.publish.schema import SessionControl, SessionMessage
from appliance.sim.clip import render_clip
from appliance.sim.motion import motion
from appliance.skeleton import JAW_A, JAW_B

CLIP_START_S = 1.0            # render_clip renders scene(1.0 + i / fps)
TOOL_OF_GRASPER = ("port0", "port1")    # the shipped configs list the right port first, as the simulator


@dataclasses.dataclass
class Result:
    """One simulated session: what the pipeline scored and what the simulator did."""

    seed: int
    summary: SessionMessage
    truth_events: list[tuple[float, str, int, str]]    # (session s, kind, bean, tool)
    truth_path_mm: dict[str, float]                     # per tool, over the frame sets it was had in
    visible_path_mm: dict[str, float]                   # per tool, while the jaw tips are in 2 views
    matched: list[tuple[str, str, float, float]]        # (kind, tool, truth s, scored s)
    missed: list[tuple[float, str, int, str]]
    phantoms: list                                      # scored events the truth does not have

    def path_error(self) -> dict[str, float]:
        """Per tool, scored path length / true path length - 1."""
        got = {t.tool: t.path_length_mm for t in self.summary.tools}
        return {k: got.get(k, 0.0) / v - 1 for k, v in self.truth_path_mm.items() if v > 0}

    def max_dt(self) -> float:
        return max((abs(s - t) for _, _, t, s in self.matched), default=0.0)


def session_config(cfg: ApplianceConfig, seconds: float, fps: float, seed: int, state_dir: Path) -> ApplianceConfig:
    """``cfg`` with the fake clip long enough for ``seconds`` at ``fps``, the simulator's seed and
    summaries written under ``state_dir``."""
    n = int(round(seconds * fps)) + 1
    fake = cfg.source.fake.model_copy(update={"clip_frames": n, "fps": fps, "replay": "wrap", "drop_rate": 0.0})
    return cfg.model_copy(update={
        "source": cfg.source.model_copy(update={"type": "fake", "fake": fake}),
        "sim": cfg.sim.model_copy(update={"seed": seed}),
        "score": cfg.score.model_copy(update={"state_dir": str(state_dir)})})


def true_paths(clip, session, graspers: int) -> tuple[dict[str, float], dict[str, float]]:
    """Per tool, the true jaw-midpoint path over consecutive frame sets the session had the
    tool in, and over those its jaw tips are inside two views' images."""
    same, visible = {}, {}
    for g in range(graspers):
        name = TOOL_OF_GRASPER[g]
        tips = np.array([t.keypoints_3d[g, [JAW_A, JAW_B]].mean(axis=0) for t in clip.truths])
        step = np.linalg.norm(np.diff(tips, axis=0), axis=1)
        _, tip, _ = session.path(name)
        had = np.isfinite(tip).all(axis=1)[:len(tips)]
        same[name] = float(step[had[1:] & had[:-1]].sum())
        vis = np.array([((t.visibility[:, g, [JAW_A, JAW_B]] > 0).all(axis=1)).sum() >= 2 for t in clip.truths])
        visible[name] = float(step[vis[1:] & vis[:-1]].sum())
    return same, visible


def run_session(cfg: ApplianceConfig, seconds: float, fps: float, seed: int, state_dir: Path,
                trainee: str = "simulator", blank: dict[str, tuple[float, float]] | None = None,
                clip=None) -> tuple[SessionMessage, object, object]:
    """Run one session through the pipeline; returns its stopped SessionMessage, the clip and
    the Session (score/session.py: its samples).
    ``blank``: {camera: (from s, to s)}, views that deliver nothing then (dropouts)."""
    cfg = session_config(cfg, seconds, fps, seed, state_dir)
    clip = clip or render_clip(cfg)
    p = Pipeline(cfg, clip=clip, realtime=False)
    p.on_session_control(SessionControl(action="start", trainee=trainee, task="bean-drop",
                                        session_id=f"sim-seed{seed}-{cfg.sim.graspers}tools"))
    src = p.source
    src.open()
    t0 = 1_000_000_000
    try:
        for i in range(cfg.source.fake.clip_frames):
            s = i / fps
            src.stalled = {cam for cam, (a, b) in (blank or {}).items() if a <= s < b}
            fs = src.read(timeout_s=1.0)
            fs = dataclasses.replace(fs, capture_ns=t0 + int(round(i * 1e9 / fps)))   # a camera's clock
            done = p.step(fs)
            p.detector.observe(done.rec)
    finally:
        src.close()
    stopped = p.scorer.stop()
    p.scorer.wait()
    return stopped, clip, p.scorer.finished


def truth_events(cfg: ApplianceConfig, clip, seed: int) -> list[tuple[float, str, int, str]]:
    n = len(clip.truths)
    end = CLIP_START_S + (n - 1) / clip.fps
    m = motion(cfg.sim.graspers, seed)
    raw = m.events(CLIP_START_S, end)
    if cfg.sim.graspers == 1:
        raw = [(t, k, b, 0) for t, k, b in raw]
    return [(t - CLIP_START_S, k, b, TOOL_OF_GRASPER[g]) for t, k, b, g in raw]


def compare(summary: SessionMessage, truth: list, tolerance_s: float, edge_s: float):
    """Match scored events to true ones (same kind and tool, nearest in time within tolerance_s).
    True events within edge_s of the session's end are not required (still pending there)."""
    scored = [e for e in summary.events if e.kind in ("picked_up", "placed")]
    used, matched, missed = set(), [], []
    for t, kind, bean, tool in truth:
        cands = [(abs(e.t_s - t), i) for i, e in enumerate(scored)
                 if i not in used and e.kind == kind and e.tool == tool and abs(e.t_s - t) <= tolerance_s]
        if cands:
            _, i = min(cands)
            used.add(i)
            matched.append((kind, tool, t, scored[i].t_s))
        elif t < summary.elapsed_s - edge_s:
            missed.append((t, kind, bean, tool))
    phantoms = [e for i, e in enumerate(scored) if i not in used]
    phantoms += [e for e in summary.events if e.kind == "dropped"]     # the simulator drops nothing
    return matched, missed, phantoms


def evaluate(cfg: ApplianceConfig, seed: int, seconds: float, fps: float, state_dir: Path,
             tolerance_s: float = 0.5, blank=None) -> Result:
    summary, clip, session = run_session(cfg, seconds, fps, seed, state_dir, blank=blank)
    truth = truth_events(cfg, clip, seed)
    matched, missed, phantoms = compare(summary, truth, tolerance_s, edge_s=cfg.score.settle_s + 0.5)
    same, visible = true_paths(clip, session, cfg.sim.graspers)
    return Result(seed, summary, truth, same, visible, matched, missed, phantoms)


def report(results: list[Result]) -> str:
    """A plain-text table: per seed and tool, events and path length against the truth."""
    lines = [f"{'seed':>4} {'tool':<6} {'placed':>6} {'truth':>5} {'picked':>6} {'truth':>5} "
             f"{'missed':>6} {'phantom':>7} {'max|dt| s':>9} {'path mm':>8} {'truth mm':>8} {'err %':>6} "
             f"{'visible mm':>10} {'had %':>5}"]
    for r in results:
        errs = r.path_error()
        for tool in sorted(r.truth_path_mm):
            tm = [m for m in r.matched if m[1] == tool]
            lines.append(
                f"{r.seed:>4} {tool:<6} "
                f"{sum(1 for e in r.summary.events if e.kind == 'placed' and e.tool == tool):>6} "
                f"{sum(1 for e in r.truth_events if e[1] == 'placed' and e[3] == tool):>5} "
                f"{sum(1 for e in r.summary.events if e.kind == 'picked_up' and e.tool == tool):>6} "
                f"{sum(1 for e in r.truth_events if e[1] == 'picked_up' and e[3] == tool):>5} "
                f"{sum(1 for e in r.missed if e[3] == tool):>6} "
                f"{sum(1 for e in r.phantoms if e.tool == tool):>7} "
                f"{max((abs(s - t) for _, _, t, s in tm), default=0.0):>9.3f} "
                f"{next((t.path_length_mm for t in r.summary.tools if t.tool == tool), 0.0):>8.1f} "
                f"{r.truth_path_mm[tool]:>8.1f} {100 * errs.get(tool, float('nan')):>6.2f} "
                f"{r.visible_path_mm[tool]:>10.1f} "
                f"{100 * r.truth_path_mm[tool] / max(r.visible_path_mm[tool], 1e-9):>5.1f}")
    return "\n".join(lines)
