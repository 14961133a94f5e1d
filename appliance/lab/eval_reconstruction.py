"""`appliance eval reconstruction`: the paper's Table I on the simulator, plus what the
paper could not measure against ground truth.

Detections (the model's, or the oracle's with pixel noise) are made once per view
and associated across all views; then for every number of views k = 2..V and
every combination of k views the keypoints are triangulated (with view
rejection) and scored: BPE_PD / PPw / PPh (graspers, beans, all), 3D error in mm
against ground truth (wrist, jaw tips, beans), shaft direction error (degrees)
and jaw angle error. ``--perturb-deg/--perturb-mm`` reconstructs with a rig whose
poses are off by that much, so the numbers are not flattered by a perfect rig.
"""
from __future__ import annotations

import itertools
import time

import numpy as np

from appliance.config import load_config
from appliance.reconstruct.ports import through_port
from appliance.reconstruct.reconstructor import Reconstructor, oriented
from appliance.skeleton import BEAN, GRASPER
from appliance.geometry.triangulate import shaft_direction, triangulate_robust


def _collect(rig, clip, detect, kpt_conf: float):
    """Per frame set: associated observations with their ground truth.

    Returns tools: list of (uv (V, 4, 2), w (V, 4), gt (4, 3), gt_opening, gt_axis);
    beans: list of (uv (V, 2), gt (3,)).
    """
    rec = Reconstructor(rig, kpt_conf_threshold=kpt_conf)
    tools, beans = [], []
    for i, truth in enumerate(clip.truths):
        dets = detect(i)
        for g in rec.associate(dets, GRASPER):
            t = rec._tool(g)
            if not np.isfinite(t.keypoints_mm[2]).all() or not len(truth.keypoints_3d):
                continue
            j = int(np.argmin(np.linalg.norm(truth.keypoints_3d[:, 2] - t.keypoints_mm[2], axis=1)))
            w = np.zeros((len(rig), 4))
            for v, d in g.items():
                w[v] = np.where(np.asarray(d.kpt_conf) >= kpt_conf, 1.0, 0.0)
            w[:, :2] = w[:, :2].min(axis=1, keepdims=True)
            tools.append((t.uv, w, truth.keypoints_3d[j], truth.opening_deg[j], truth.shaft_axis[j]))
        for g in rec.associate(dets, BEAN):
            uv = np.full((len(rig), 2), np.nan)
            for v, d in g.items():
                uv[v] = np.asarray(d.keypoints, float).mean(axis=0)
            X = rig.triangulate(uv[:, None])[0]
            if np.isfinite(X).all() and len(truth.beans_3d):
                j = int(np.argmin(np.linalg.norm(truth.beans_3d - X, axis=1)))
                if np.linalg.norm(truth.beans_3d[j] - X) < 15:
                    beans.append((uv, truth.beans_3d[j]))
    return tools, beans


def _axis_deg(u: np.ndarray, axis: np.ndarray) -> float:
    """Angle in degrees between a unit direction and the true unit axis, either sign."""
    return float(np.degrees(np.arccos(min(1.0, abs(u @ axis)))))


def _score(rig, views, tools, beans, threshold_px, ports=(), port_max_deg=30.0):
    sub = rig.subset([rig.names[v] for v in views])
    W, H = rig[0].size
    out = {}
    d_tool, d_bean = [], []
    err = {"wrist": [], "jaw": [], "bean": [], "shaft_deg": [], "shaft_port_deg": [], "jaw_angle_deg": []}
    ports = np.asarray(ports, float).reshape(-1, 3)
    if tools:
        uv = np.stack([t[0][list(views)] for t in tools], axis=1)  # (k, T, 4, 2)
        w = np.stack([t[1][list(views)] for t in tools], axis=1)   # (k, T, 4)
        k, T = uv.shape[:2]
        uvf = np.where(w[..., None] > 0, uv, np.nan).reshape(k, T * 4, 2)
        tri = triangulate_robust(sub.P, sub.undistort(uvf), None, threshold_px)
        X = tri.X.reshape(T, 4, 3)
        d = np.linalg.norm(sub.project(tri.X) - uvf, axis=-1)
        d_tool = d[tri.used & np.isfinite(d)]
        gt = np.stack([t[2] for t in tools])
        err["wrist"] = np.linalg.norm(X[:, 2] - gt[:, 2], axis=1)
        straight = np.linalg.norm(X[:, :2] - gt[:, :2], axis=-1).max(axis=1)
        swapped = np.linalg.norm(X[:, [1, 0]] - gt[:, :2], axis=-1).max(axis=1)
        pick = straight <= swapped
        jaw = np.where(pick[:, None], np.linalg.norm(X[:, :2] - gt[:, :2], axis=-1),
                       np.linalg.norm(X[:, [1, 0]] - gt[:, :2], axis=-1))
        err["jaw"] = jaw.ravel()
        for n in range(T):
            ok = np.isfinite(uvf[:, 4 * n + 2]).all(axis=1) & np.isfinite(uvf[:, 4 * n + 3]).all(axis=1)
            if ok.sum() >= 2:
                rw = np.stack([sub[v].ray(uvf[v, 4 * n + 2][None])[0] for v in np.nonzero(ok)[0]])
                ra = np.stack([sub[v].ray(uvf[v, 4 * n + 3][None])[0] for v in np.nonzero(ok)[0]])
                u = shaft_direction(rw, ra)
                if np.isfinite(u).all():
                    err["shaft_deg"].append(_axis_deg(u, tools[n][4]))
                    if len(ports):  # what the daemon publishes when the config gives the ports
                        up, _ = through_port(X[n, 2], oriented(u, X[n]), ports, port_max_deg)
                        err["shaft_port_deg"].append(_axis_deg(up, tools[n][4]))
            if np.isfinite(X[n, :3]).all():
                da, db = X[n, 0] - X[n, 2], X[n, 1] - X[n, 2]
                ang = np.degrees(np.arccos(np.clip(da @ db / np.linalg.norm(da) / np.linalg.norm(db), -1, 1)))
                err["jaw_angle_deg"].append(abs(ang - tools[n][3]))
    if beans:
        uv = np.stack([b[0][list(views)] for b in beans], axis=1)  # (k, B, 2)
        tri = triangulate_robust(sub.P, sub.undistort(uv), None, threshold_px)
        d = np.linalg.norm(sub.project(tri.X) - uv, axis=-1)
        d_bean = d[tri.used & np.isfinite(d)]
        err["bean"] = np.linalg.norm(tri.X - np.stack([b[1] for b in beans]), axis=1)
    for name, dd in (("bean", d_bean), ("grasper", d_tool)):
        dd = np.asarray(dd)
        out[f"BPE_PD_{name}"] = float(dd.mean()) if dd.size else None
    both = np.concatenate([np.asarray(d_bean), np.asarray(d_tool)])
    out["BPE_PD"] = float(both.mean()) if both.size else None
    out["BPE_PPw"] = out["BPE_PD"] / W if both.size else None
    out["BPE_PPh"] = out["BPE_PD"] / H if both.size else None
    for k_, v in err.items():
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        out[f"{k_}_median"] = float(np.median(v)) if v.size else None
        out[f"{k_}_mean"] = float(v.mean()) if v.size else None
    return out


def _daemon_detection(cfg, clip, rig, views=None):
    """Frame set i -> detections, as the daemon makes them: the configured stage (full passes,
    or tracker-guided windows placed from the tracked reconstruction on the rig it believes).
    ``views``: the clip's views this daemon has (its rig is ``rig`` of those views)."""
    import cv2

    from appliance.pipeline.build import build_detector
    from appliance.reconstruct.track import Tracker

    stage = build_detector(cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"type": "onnx"})}),
                           rig=rig)
    rec = Reconstructor.from_config(rig, cfg)
    tracker = Tracker.from_config(cfg)

    views = list(range(len(clip.jpegs[0]))) if views is None else list(views)

    class Frames:
        def __init__(self, i):
            self.images = lambda: [cv2.imdecode(np.frombuffer(clip.jpegs[i][v], np.uint8), cv2.IMREAD_COLOR)
                                   for v in views]

    def detect(i):
        dets = stage.detect_frameset(Frames(i))
        stage.observe(tracker.update(rec(dets, tracker.priors()), i / clip.fps))
        return dets

    return detect


def _published(cfg, rig, clip, dets: dict, views) -> dict:
    """What the daemon publishes from these views' detections: the configured reconstruction
    (its trocar ports too) and tracker (smoothing, holds) over the clip in order, scored
    against the truth. Held poses are left out (they are flagged as such on the wire)."""
    from appliance.reconstruct.track import Tracker

    views = list(views)
    sub = rig.subset([rig.names[v] for v in views])
    rec = Reconstructor.from_config(sub, cfg)
    tracker = Tracker.from_config(cfg)
    err = pose_errors()
    for i in sorted(dets):
        out = tracker.update(rec([dets[i][v] for v in views], tracker.priors()), i / clip.fps)
        score_poses(out, clip.truths[i], err)
    return {"views": len(views), **pose_medians(err)}


def pose_errors() -> dict[str, list[float]]:
    return {"wrist": [], "jaw": [], "shaft_deg": [], "jaw_angle_deg": []}


def score_poses(rec, truth, err: dict[str, list[float]]) -> None:
    """Append each published (not held) tool's errors against the nearest true tool: wrist mm,
    jaw mm (the worse tip, in the better order; none where the pose's jaws are unknown), shaft
    and jaw-angle degrees."""
    for t in rec.tools:
        k = t.keypoints_mm
        if t.held or not np.isfinite(k[2]).all() or not len(truth.keypoints_3d):
            continue
        j = int(np.argmin(np.linalg.norm(truth.keypoints_3d[:, 2] - k[2], axis=1)))
        g = truth.keypoints_3d[j]
        err["wrist"].append(np.linalg.norm(k[2] - g[2]))
        jaw = min(np.linalg.norm(k[[0, 1]] - g[[0, 1]], axis=1).max(),
                  np.linalg.norm(k[[1, 0]] - g[[0, 1]], axis=1).max())
        if np.isfinite(jaw):        # jaws published as unknown (null) are counted, not scored
            err["jaw"].append(jaw)
        if np.isfinite(t.shaft_dir).all():
            err["shaft_deg"].append(_axis_deg(t.shaft_dir, truth.shaft_axis[j]))
        if np.isfinite(t.jaw_angle_deg):
            err["jaw_angle_deg"].append(abs(t.jaw_angle_deg - truth.opening_deg[j]))


def pose_medians(err: dict[str, list[float]]) -> dict:
    out: dict = {"tool_poses": len(err["wrist"]), "jaws_unknown": len(err["wrist"]) - len(err["jaw"])}
    for k_, v in err.items():
        v = np.asarray(v, float)
        out[f"{k_}_median"] = float(np.median(v)) if v.size else None
    return out


def evaluate(config: str | None, frames: int, detector: str, noise_px: float, perturb_deg: float,
             perturb_mm: float, threshold_px: float | None = None, seed: int = 0, progress=print) -> dict:
    from appliance.pipeline.build import build_rig
    from appliance.sim.clip import render_clip
    from appliance.sim.rigs import perturb

    cfg = load_config(config)
    if threshold_px is None:
        threshold_px = cfg.reconstruct.reject_threshold_px
    cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"arrays": ["left", "right"]}),
                                 "calibration": cfg.calibration.model_copy(update={"file": ""})})
    t0 = time.perf_counter()
    clip = render_clip(cfg, frames=frames, progress=progress)
    true_rig = build_rig(cfg)
    if detector == "oracle":
        from appliance.sim.oracle import OracleDetector

        oracle = OracleDetector(noise_px, seed)
        detect = lambda i: oracle.detect_truth(clip.truths[i])  # noqa: E731
    rig = perturb(true_rig, perturb_deg, perturb_mm, seed) if (perturb_deg or perturb_mm) else true_rig
    if detector != "oracle":
        detect = _daemon_detection(cfg, clip, rig)
    seen: dict[int, list] = {}

    def detect_once(i):  # the published-pose rows below reuse these detections
        seen[i] = detect(i)
        return seen[i]

    tools, beans = _collect(rig, clip, detect_once, cfg.detector.kpt_conf_threshold)
    ports = (cfg.reconstruct.ports, cfg.reconstruct.port_max_deg)
    t1 = time.perf_counter()
    V = len(rig)
    table = {}
    for k in range(2, V + 1):
        rows = [_score(rig, c, tools, beans, threshold_px, *ports) for c in itertools.combinations(range(V), k)]
        table[k] = {key: (float(np.mean([r[key] for r in rows if r[key] is not None]))
                          if any(r[key] is not None for r in rows) else None) for key in rows[0]}
        table[k]["combinations"] = len(rows)
    one_array = _score(rig, tuple(range(5)), tools, beans, threshold_px, *ports)
    seen5 = seen
    if detector != "oracle":   # a daemon with one array: its detection stage plans for 5 views
        sub = rig.subset(rig.names[:5])
        detect5 = _daemon_detection(cfg, clip, sub, range(5))
        seen5 = {i: detect5(i) + [[] for _ in range(V - 5)] for i in range(len(clip.truths))}
    published = {"one_array_5_views": _published(cfg, rig, clip, seen5, range(5)),
                 "all_views": _published(cfg, rig, clip, seen, range(V))}
    return {"detector": detector if detector != "oracle" else f"oracle (noise {noise_px} px)",
            "perturbation": {"rot_deg": perturb_deg, "trans_mm": perturb_mm}, "threshold_px": threshold_px,
            "frames": frames, "tool_instances": len(tools), "bean_instances": len(beans),
            "per_views": table, "one_array_5_views": one_array, "published": published,
            "seconds": {"detect_and_associate": t1 - t0, "score": time.perf_counter() - t1}}


def format_table(res: dict) -> str:
    f = lambda v, pct=False: "   -  " if v is None else (f"{100 * v:6.3f}%" if pct else f"{v:7.3f}")  # noqa: E731
    lines = [f"Reconstruction on the simulator: {res['detector']}, calibration perturbed by "
             f"{res['perturbation']['rot_deg']} deg / {res['perturbation']['trans_mm']} mm, "
             f"{res['tool_instances']} grasper and {res['bean_instances']} bean instances, views rejected "
             f"beyond {res.get('threshold_px', '?')} px",
             "views  BPE_PD bean grasper   avg   BPE_PPw  BPE_PPh | 3D median mm: wrist   jaw  bean | "
             "shaft deg: eq. 1-2  port | jaw angle deg"]
    rows = list(res["per_views"].items())[::-1] + [("5 (one array)", res["one_array_5_views"])]
    for k, r in rows:
        lines.append(f"{str(k):>5} {f(r['BPE_PD_bean'])} {f(r['BPE_PD_grasper'])} {f(r['BPE_PD'])} "
                     f"{f(r['BPE_PPw'], True)} {f(r['BPE_PPh'], True)} |        {f(r['wrist_median'])} "
                     f"{f(r['jaw_median'])} {f(r['bean_median'])} |         {f(r['shaft_deg_median'])} "
                     f"{f(r['shaft_port_deg_median'])} | "
                     f"{f(r['jaw_angle_deg_median'])}")
    lines.append("Published poses (the daemon's reconstruction and tracker over the clip in order; "
                 "held poses left out), medians:")
    for name, r in res.get("published", {}).items():
        lines.append(f"  {name:<18} {r['tool_poses']:4d} poses: wrist {f(r['wrist_median'])} mm, jaw "
                     f"{f(r['jaw_median'])} mm, shaft {f(r['shaft_deg_median'])} deg, jaw angle "
                     f"{f(r['jaw_angle_deg_median'])} deg")
    return "\n".join(lines)
