"""Mining scored against the simulator's truth: where the model really erred, how many flags point
there, and how far the pre-labels are from the true keypoints (the done-when check of
``appliance dataset mine`` on a simulated box, bench/mine_unseen.py).

A view is wrong when the model, at its operating threshold, misses a grasper whose head is in
the view (two or more of its jaws and wrist visible), puts one's wrist or a jaw more than
``misplaced_px`` off, sees a grasper where none is (its wrist ``phantom_px`` from every true
one), misses a visible bean or sees one where none is.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.lab.mine import KINDS, Miner, MinedSet
from appliance.lab.prelabel import prelabels
from appliance.sim import VISIBLE, GroundTruth
from appliance.skeleton import BEAN, CLASSES, GRASPER, JAW_A, JAW_B, JAWS, WRIST


@dataclass(frozen=True)
class TruthSettings:
    match_px: float = 15.0        # a detection's wrist this near a true one is that tool's
    misplaced_px: float = 8.0
    phantom_px: float = 25.0
    bean_match_px: float = 6.0


def _kp_error(det_kp: np.ndarray, true_kp: np.ndarray) -> np.ndarray:
    """(4,) px errors, the jaws in the better order."""
    d = np.linalg.norm(det_kp - true_kp, axis=1)
    sw = np.linalg.norm(det_kp[[JAW_B, JAW_A]] - true_kp[list(JAWS)], axis=1)
    if sw.sum() < d[list(JAWS)].sum():
        d[list(JAWS)] = sw
    return d


def view_errors(dets: list, truth: GroundTruth, v: int, s: TruthSettings = TruthSettings()) -> list[str]:
    """What the model got wrong in view v (empty: nothing), one word a mistake."""
    out = []
    tools = [d for d in dets if d.cls == GRASPER]
    used = set()
    for t in range(truth.keypoints_2d.shape[1]):
        vis = truth.visibility[v, t]
        if (vis[[JAW_A, JAW_B, WRIST]] == VISIBLE).sum() < 2:
            continue
        true_kp = truth.keypoints_2d[v, t]
        best, err = None, np.inf
        for i, d in enumerate(tools):
            e = np.linalg.norm(np.asarray(d.keypoints)[WRIST] - true_kp[WRIST])
            if i not in used and e < err:
                best, err = i, e
        if best is None or err > s.match_px:
            out.append("missed_grasper")
            continue
        used.add(best)
        e = _kp_error(np.asarray(tools[best].keypoints, float), true_kp)
        head = [k for k in (JAW_A, JAW_B, WRIST) if vis[k] == VISIBLE]
        if (e[head] > s.misplaced_px).any():
            out.append("misplaced_grasper")
    for i, d in enumerate(tools):
        if i in used:
            continue
        near = np.linalg.norm(truth.keypoints_2d[v, :, WRIST] - np.asarray(d.keypoints)[WRIST], axis=-1)
        if not (near < s.phantom_px).any():
            out.append("phantom_grasper")
    beans = np.array([np.asarray(d.keypoints, float).mean(axis=0) for d in dets if d.cls == BEAN]).reshape(-1, 2)
    true_b = truth.beans_2d[v]
    for b in range(true_b.shape[0]):
        if truth.bean_visibility[v, b] == VISIBLE and not (np.linalg.norm(beans - true_b[b], axis=1)
                                                           < s.bean_match_px).any():
            out.append("missed_bean")
    for c in beans:
        if not (np.linalg.norm(true_b - c, axis=1) < 2 * s.bean_match_px).any():
            out.append("phantom_bean")
    return out


def score_flags(miner: Miner, truths: list[GroundTruth], chosen: list[MinedSet],
                s: TruthSettings = TruthSettings()) -> dict:
    """Precision of the flags (of the views flagged, how many the model got wrong) and recall (of
    the wrong views, how many a flag names), over every frame set and the kept ones: for any
    mistake, and per class (a grasper flag against a grasper mistake), by kind."""
    wrong: dict[tuple[int, int], list[str]] = {}
    for m, truth in zip(miner.sets, truths):
        for v in range(len(miner.rig)):
            if m.present[v]:
                wrong[(m.index, v)] = view_errors(m.detections[v], truth, v, s)
    kept = {m.index for m in chosen}

    def table(cls: str | None) -> dict:
        bad = {k for k, e in wrong.items() if any(cls is None or w.endswith(cls) for w in e)}
        flags = [(m.index, f.view, f.kind) for m in miner.sets for f in m.flags
                 if cls is None or CLASSES[f.cls] == cls]
        out = {"wrong_views": len(bad)}
        for name, sel in (("all", lambda i: True), ("kept", lambda i: i in kept)):
            views = {(i, v) for i, v, _ in flags if sel(i)}
            hits = len(views & bad)
            universe = {k for k in bad if sel(k[0])}
            out[name] = {"flagged_views": len(views), "wrong": hits,
                         "precision": hits / len(views) if views else float("nan"),
                         "recall": len(views & universe) / len(universe) if universe else float("nan")}
        out["by_kind"] = {}
        for kind in KINDS:
            views = {(i, v) for i, v, k in flags if k == kind}
            out["by_kind"][kind] = {"flagged_views": len(views),
                                    "precision": len(views & bad) / len(views) if views else float("nan")}
        return out

    mistakes: dict[str, int] = {}
    for e in wrong.values():
        for w in e:
            mistakes[w] = mistakes.get(w, 0) + 1
    return {"views": len(wrong), "mistakes": mistakes, "any": table(None),
            **{c: table(c) for c in CLASSES},
            "kept_frame_sets": {"frame_sets": len(chosen),
                                "with_a_grasper_mistake": sum(any(any(w.endswith("grasper") for w in
                                                                      wrong.get((m.index, v), []))
                                                                  for v in range(len(miner.rig))) for m in chosen)}}


def score_prelabels(miner: Miner, truths: list[GroundTruth], chosen: list[MinedSet], min_views: int = 3) -> dict:
    """Pixel error of the pre-labelled graspers' keypoints (true ones in the image) and bean centres
    placed by ``min_views`` or more views, in the kept frame sets' flagged views."""
    errs = {"jaw": [], "wrist": [], "shaft": [], "bean": []}
    fewer = 0
    for m in chosen:
        truth = truths[m.index]
        for v in m.views():
            for p in prelabels(miner, m, v):
                if p.views < min_views:
                    fewer += 1
                    continue
                kp = p.label.keypoints
                if p.label.cls == BEAN:
                    d = np.linalg.norm(truth.beans_2d[v] - kp[0, :2], axis=1) if truth.beans_2d.shape[1] else []
                    if len(d):
                        errs["bean"].append(float(np.min(d)))
                    continue
                if not truth.keypoints_2d.shape[1]:
                    continue
                t = int(np.argmin(np.linalg.norm(truth.keypoints_2d[v, :, WRIST] - kp[WRIST, :2], axis=1)))
                inside = (truth.visibility[v, t] > 0) & (kp[:, 2] > 0)
                e = _kp_error(kp[:, :2], truth.keypoints_2d[v, t])
                for k, name in ((JAW_A, "jaw"), (JAW_B, "jaw"), (WRIST, "wrist"), (3, "shaft")):
                    if inside[k]:
                        errs[name].append(float(e[k]))
    grasper = errs["jaw"] + errs["wrist"] + errs["shaft"]
    med = lambda x: float(np.median(x)) if x else float("nan")   # noqa: E731
    return {"min_views": min_views, "grasper_keypoints": len(grasper), "grasper_median_px": med(grasper),
            "grasper_p90_px": float(np.percentile(grasper, 90)) if grasper else float("nan"),
            **{f"{k}_median_px": med(v) for k, v in errs.items()}, "beans": len(errs["bean"]),
            "fewer_views": fewer}


def model_recall(miner: Miner, truths: list[GroundTruth]) -> dict:
    """What the model alone found over every view of every mined frame set: true grasper heads
    (two or more of jaws and wrist visible) and visible beans, and the views' phantoms."""
    n = {"grasper_heads": 0, "missed": 0, "beans": 0, "missed_beans": 0, "phantom_graspers": 0,
         "phantom_beans": 0, "misplaced": 0}
    for m, truth in zip(miner.sets, truths):
        for v in range(len(miner.rig)):
            e = view_errors(m.detections[v], truth, v)
            n["missed"] += e.count("missed_grasper")
            n["missed_beans"] += e.count("missed_bean")
            n["phantom_graspers"] += e.count("phantom_grasper")
            n["phantom_beans"] += e.count("phantom_bean")
            n["misplaced"] += e.count("misplaced_grasper")
            n["grasper_heads"] += int(((truth.visibility[v][:, :3] == VISIBLE).sum(1) >= 2).sum())
            n["beans"] += int((truth.bean_visibility[v] == VISIBLE).sum())
    return {"grasper_head_recall": 1 - n["missed"] / max(1, n["grasper_heads"]),
            "bean_recall": 1 - n["missed_beans"] / max(1, n["beans"]), **n}
