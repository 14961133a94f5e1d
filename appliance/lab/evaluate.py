"""Detector evaluation on the validation variants S1-S4 (the paper's Table II).

Object detection is scored by box IoU, pose by OKS with the paper's formula

    OKS = sum_i exp(-d_i^2 / (2 s^2 k_i^2)) 1(v_i > 0) / sum_i 1(v_i > 0),  s^2 = box W x H,

k_i per keypoint (config ``detector.oks_sigmas``: K values for every class, an
(nc, K) list, or class name -> K values). Ultralytics' own val is far more
lenient: sigma 1/K and area 0.53 W H, i.e. k = 0.364 for K = 4. Matching and AP follow COCOeval exactly (greedy by
score, 101 recall points, IoU/OKS thresholds 0.50:0.05:0.95, a ground truth
without visible keypoints is ignored for pose), so our pose mAP equals
pycocotools' with ``area = W*H`` and ``kpt_oks_sigmas = k / 2`` (a test checks).
Precision and recall are at the appliance's operating threshold
(``detector.conf_threshold``) and IoU/OKS 0.5.

The jaw tips are unordered: with ``symmetric_jaws`` OKS takes the better of the
two jaw assignments, and the jaw pixel error always does.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from appliance.errors import ApplianceError
from appliance.skeleton import GRASPER, JAWS, WRIST

VARIANTS = ("S1", "S2", "S3", "S4")
THRESHOLDS = np.linspace(0.5, 0.95, 10)
RECALL_POINTS = np.linspace(0.0, 1.0, 101)


@dataclass(frozen=True)
class Objects:
    """The objects of one image. cls (N,), box (N, 4) x0 y0 x1 y1 px, kpts (N, K, 3) x y v (v: score for predictions)."""

    cls: np.ndarray
    box: np.ndarray
    kpts: np.ndarray
    score: np.ndarray | None = None

    @classmethod
    def empty(cls, k: int = 4) -> Objects:
        return cls(np.zeros(0, int), np.zeros((0, 4)), np.zeros((0, k, 3)), np.zeros(0))

    def take(self, idx) -> Objects:
        return Objects(self.cls[idx], self.box[idx], self.kpts[idx],
                       None if self.score is None else self.score[idx])


def read_labels(path: Path, image_hw: tuple[int, int], k: int = 4) -> Objects:
    """Ultralytics pose labels (cls cx cy w h then K x (x y v), normalised) in pixels."""
    h, w = image_hw
    try:
        rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except FileNotFoundError:
        rows = []
    if not rows:
        return Objects.empty(k)
    a = np.asarray(rows, float)
    if a.shape[1] != 5 + 3 * k:
        raise ApplianceError(f"{path}: {a.shape[1]} columns, expected {5 + 3 * k} (cls box and {k} keypoints)")
    cx, cy, bw, bh = a[:, 1] * w, a[:, 2] * h, a[:, 3] * w, a[:, 4] * h
    box = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
    kp = a[:, 5:].reshape(-1, k, 3).copy()
    kp[..., 0] *= w
    kp[..., 1] *= h
    return Objects(a[:, 0].astype(int), box, kp)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes a (N, 4) and b (M, 4), x0 y0 x1 y1 -> (N, M)."""
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = iw.clip(0) * ih.clip(0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def oks(pred: np.ndarray, gt: np.ndarray, area: np.ndarray, k: np.ndarray,
        swaps: Sequence[tuple[int, int]] = (), box: np.ndarray | None = None) -> np.ndarray:
    """Object keypoint similarity (paper's formula) of pred (N, K, 2) vs gt (M, K, 3) -> (N, M).

    area (M,): s^2 = box W x H; k (K,) or (M, K): per-keypoint constants.
    ``swaps`` lists keypoint pairs that may be exchanged (the jaws): the better
    assignment counts. A gt with no visible keypoint (it is ignored in the
    scores) is compared as COCOeval does, by distance to its box (M, 4) grown
    by its size on each side; without ``box`` it gets 0.
    """
    k = np.broadcast_to(np.asarray(k, float), (gt.shape[0], gt.shape[1]))
    vis = gt[None, :, :, 2] > 0                                       # (1, M, K)
    nvis = vis.sum(-1)
    scale = (k[None] ** 2) * (area[None, :, None] + np.spacing(1)) * 2  # COCOeval's order of operations

    def one(p):
        d2 = ((p[:, None, :, :] - gt[None, :, :, :2]) ** 2).sum(-1)  # (N, M, K)
        return (np.exp(-d2 / scale) * vis).sum(-1) / np.maximum(nvis, 1)

    best = one(pred)
    for i, j in swaps:
        perm = np.arange(pred.shape[1])
        perm[[i, j]] = perm[[j, i]]
        best = np.maximum(best, one(pred[:, perm]))
    if box is None or nvis.all():
        return np.where(nvis > 0, best, 0.0)
    w, h = box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]
    x0, x1, y0, y1 = box[:, 0] - w, box[:, 2] + w, box[:, 1] - h, box[:, 3] + h
    px, py = pred[:, None, :, 0], pred[:, None, :, 1]                 # (N, 1, K)
    dx = np.maximum(0, x0[None, :, None] - px) + np.maximum(0, px - x1[None, :, None])
    dy = np.maximum(0, y0[None, :, None] - py) + np.maximum(0, py - y1[None, :, None])
    outside = np.exp(-(dx ** 2 + dy ** 2) / scale).mean(-1)
    return np.where(nvis > 0, best, outside)


def greedy_match(sim: np.ndarray, gt_ignore: np.ndarray, thresholds: np.ndarray = THRESHOLDS):
    """COCOeval's matching. sim (D, G) with D sorted by score (descending) ->
    (matched gt index (T, D), -1 for none; det ignored, i.e. matched to an ignored gt (T, D)).

    Each detection takes the unmatched gt it is most similar to (at least the
    threshold), preferring gt that is not ignored.
    """
    nd, ng = sim.shape
    m_out = -np.ones((len(thresholds), nd), int)
    dt_ig = np.zeros((len(thresholds), nd), bool)
    if nd == 0 or ng == 0:
        return m_out, dt_ig
    rows = np.flatnonzero(sim.max(1) >= min(thresholds.min(), 1 - 1e-10))
    rev = slice(None, None, -1)
    for t, thr in enumerate(thresholds):
        thr = min(thr, 1 - 1e-10)
        taken = np.zeros(ng, bool)
        for d in rows:
            ok = ~taken & (sim[d] >= thr)
            if not ok.any():
                continue
            pick = ok & ~gt_ignore if (ok & ~gt_ignore).any() else ok
            vals = np.where(pick, sim[d], -np.inf)
            m = ng - 1 - int(np.argmax(vals[rev]))                    # ties: the last, as COCOeval
            taken[m] = True
            m_out[t, d] = m
            dt_ig[t, d] = gt_ignore[m]
    return m_out, dt_ig


def coco_ap(scores: np.ndarray, tp: np.ndarray, ignore: np.ndarray, n_gt: int) -> np.ndarray:
    """101-point AP per threshold as COCOeval.accumulate. scores (D,), tp/ignore (T, D) -> (T,), NaN when n_gt is 0."""
    if n_gt == 0:
        return np.full(tp.shape[0], np.nan)
    order = np.argsort(-scores, kind="mergesort")
    tp, ignore = tp[:, order], ignore[:, order]
    tps = np.cumsum(tp & ~ignore, 1, dtype=float)
    fps = np.cumsum(~tp & ~ignore, 1, dtype=float)
    ap = np.zeros(tp.shape[0])
    for t in range(tp.shape[0]):
        rc = tps[t] / n_gt
        pr = tps[t] / (tps[t] + fps[t] + np.spacing(1))
        pr = np.maximum.accumulate(pr[::-1])[::-1]                    # precision envelope
        idx = np.searchsorted(rc, RECALL_POINTS, side="left")
        ok = idx < pr.size
        q = np.zeros(RECALL_POINTS.size)
        q[ok] = pr[idx[ok]]
        ap[t] = q.mean()
    return ap


@dataclass
class _Tally:
    """Per class and kind (box or pose): detections' scores and matches over all images."""

    scores: list
    tp: list
    ignore: list
    n_gt: int = 0


def score(preds: Sequence[Objects], truths: Sequence[Objects], sigmas, nc: int, conf_threshold: float,
          max_dets: int = 100, symmetric_jaws: bool = True) -> dict:
    """Box and pose P, R, mAP@50, mAP@50:95 per class and overall, and keypoint pixel errors.

    preds[i].kpts (N, K, 3) carry x, y, confidence; truths[i].kpts x, y, v.
    """
    sig = np.asarray(sigmas, float)
    swaps = [JAWS] if symmetric_jaws else []
    tally = {(kind, c): _Tally([], [], []) for kind in ("box", "pose") for c in range(nc)}
    errors: dict[str, list[float]] = {"jaw_px": [], "wrist_px": [], "shaft_px": [], "bean_px": []}
    sizes: dict[int, list[tuple[float, bool]]] = {c: [] for c in range(nc)}   # (box side px, found)
    for pred, gt in zip(preds, truths):
        for c in range(nc):
            g = gt.take(gt.cls == c)
            p = pred.take(pred.cls == c)
            p = p.take(np.argsort(-p.score, kind="mergesort")[:max_dets])
            area = (g.box[:, 2] - g.box[:, 0]) * (g.box[:, 3] - g.box[:, 1])
            k = sig[c] if sig.ndim == 2 else sig
            for kind in ("box", "pose"):
                if kind == "box":
                    sim, ig = box_iou(p.box, g.box), np.zeros(len(g.cls), bool)
                else:
                    sim = oks(p.kpts[..., :2], g.kpts, area, k, swaps, g.box)
                    ig = (g.kpts[..., 2] > 0).sum(-1) == 0
                m, dt_ig = greedy_match(sim, ig)
                tl = tally[kind, c]
                tl.scores.append(p.score)
                tl.tp.append(m > -1)
                tl.ignore.append(dt_ig)
                tl.n_gt += int((~ig).sum())
                if kind == "box":
                    sel = (m[0] > -1) & (p.score > conf_threshold)
                    _pixel_errors(p.kpts[sel, :, :2], g.kpts[m[0][sel]], c, errors)
                    found = np.zeros(len(g.cls), bool)
                    found[m[0][sel]] = True
                    sizes[c] += zip(np.sqrt(np.maximum(area, 0)).tolist(), found.tolist())
    out: dict = {"conf_threshold": conf_threshold, "max_dets": max_dets}
    for kind in ("box", "pose"):
        rows = {}
        out[f"{kind}_best_f1"] = _best_f1([tally[kind, c] for c in range(nc)])
        for c in range(nc):
            tl = tally[kind, c]
            s = np.concatenate(tl.scores) if tl.scores else np.zeros(0)
            tp = np.concatenate(tl.tp, 1) if tl.tp else np.zeros((len(THRESHOLDS), 0), bool)
            ig = np.concatenate(tl.ignore, 1) if tl.ignore else np.zeros_like(tp)
            ap = coco_ap(s, tp, ig, tl.n_gt)
            live = (s > conf_threshold) & ~ig[0]
            ntp = int((tp[0] & live).sum())
            ndet = int(live.sum())
            rows[c] = {"precision": ntp / ndet if ndet else (1.0 if tl.n_gt == 0 else 0.0),
                       "recall": ntp / tl.n_gt if tl.n_gt else float("nan"),
                       "map50": float(ap[0]), "map50_95": float(np.mean(ap)),
                       "n_gt": tl.n_gt, "n_det": ndet}
        valid = [r for r in rows.values() if r["n_gt"] > 0]
        out[kind] = {key: float(np.mean([r[key] for r in valid])) if valid else float("nan")
                     for key in ("precision", "recall", "map50", "map50_95")}
        out[kind]["per_class"] = rows
    out["box_recall_by_size"] = {c: _by_size(sizes[c]) for c in range(nc)}
    out["median_px"] = {k: (float(np.median(v)) if v else float("nan")) for k, v in errors.items()}
    out["p90_px"] = {k: (float(np.percentile(v, 90)) if v else float("nan")) for k, v in errors.items()}
    out["n_px"] = {k: len(v) for k, v in errors.items()}
    return out


SIZE_BINS_PX = (0, 8, 16, 32, 64, 128)


def _by_size(rows: list[tuple[float, bool]]) -> list[dict]:
    """Box recall (IoU 0.5, above the confidence threshold) by the labelled box's side
    (sqrt of its area) in ``SIZE_BINS_PX``: where the misses are (a bean in a cup, a head cut
    by the frame's edge)."""
    side = np.array([r[0] for r in rows], float)
    found = np.array([r[1] for r in rows], bool)
    out = []
    for lo, hi in zip(SIZE_BINS_PX, SIZE_BINS_PX[1:] + (float("inf"),)):
        sel = (side >= lo) & (side < hi)
        if sel.any():
            out.append({"side_px": [lo, None if hi == float("inf") else hi], "n_gt": int(sel.sum()),
                        "recall": float(found[sel].mean())})
    return out


def _best_f1(tallies, grid=np.round(np.arange(0.05, 0.96, 0.01), 2)) -> dict:
    """The one confidence threshold (of ``grid``) with the best class-mean F1 at IoU/OKS 0.5:
    where Ultralytics' val reports its P and R, so the two are comparable."""
    curves = []
    for tl in tallies:
        if tl.n_gt == 0 or not tl.scores:
            continue
        s = np.concatenate(tl.scores)
        tp = np.concatenate(tl.tp, 1)[0]
        live = ~np.concatenate(tl.ignore, 1)[0]
        above = s[None, :] > grid[:, None]                    # (T, N)
        ndet = (above & live).sum(1)
        ntp = (above & live & tp).sum(1)
        p = np.where(ndet > 0, ntp / np.maximum(ndet, 1), 1.0)
        r = ntp / tl.n_gt
        curves.append((p, r))
    if not curves:
        return {"conf": None, "precision": float("nan"), "recall": float("nan"), "f1": float("nan")}
    p = np.mean([c[0] for c in curves], 0)
    r = np.mean([c[1] for c in curves], 0)
    f1 = 2 * p * r / np.maximum(p + r, 1e-9)
    i = int(np.argmax(f1))
    return {"conf": float(grid[i]), "precision": float(p[i]), "recall": float(r[i]), "f1": float(f1[i])}


def _pixel_errors(pk: np.ndarray, gk: np.ndarray, c: int, errors: dict) -> None:
    """Keypoint errors of matched pairs pk (N, K, 2) vs gk (N, K, 3), visible (v > 0) ground truth only."""
    for p, g in zip(pk, gk):
        vis = g[:, 2] > 0
        d = np.linalg.norm(p - g[:, :2], axis=1)
        if c == GRASPER:
            a, b = JAWS
            swapped = np.linalg.norm(p[[b, a]] - g[[a, b], :2], axis=1)
            direct, cross = d[[a, b]], swapped
            use = cross if (cross * vis[[a, b]]).sum() < (direct * vis[[a, b]]).sum() else direct
            errors["jaw_px"] += [float(e) for e, v in zip(use, vis[[a, b]]) if v]
            if vis[WRIST]:
                errors["wrist_px"].append(float(d[WRIST]))
            if vis[3]:
                errors["shaft_px"].append(float(d[3]))
        elif vis.any():
            centre = p.mean(0)
            errors["bean_px"].append(float(np.linalg.norm(centre - g[vis, :2].mean(0))))


def predictions(dets) -> Objects:
    """Objects from one view's list of appliance.detect.model.Detection."""
    if not dets:
        return Objects.empty()
    kp = np.stack([np.concatenate([d.keypoints, d.kpt_conf[:, None]], 1) for d in dets])
    return Objects(np.array([d.cls for d in dets]), np.stack([d.box for d in dets]), kp,
                   np.array([d.score for d in dets]))


def evaluate(detector, data: Path, variants: Iterable[str] = VARIANTS, sigmas=(0.025, 0.025, 0.025, 0.05),
             conf_threshold: float = 0.35, views: int = 5, limit: int | None = None,
             symmetric_jaws: bool = True) -> dict:
    """Run ``detector`` (its conf_threshold should be low, e.g. 0.001) on each variant's images and score them."""
    import cv2

    result = {"data": str(data), "model": str(getattr(detector, "path", "")),
              "names": {int(k): v for k, v in detector.names.items()}, "conf_threshold": conf_threshold,
              "sigmas": np.asarray(sigmas).tolist(), "symmetric_jaws": symmetric_jaws, "variants": {}}
    nc = len(detector.names)
    for var in variants:
        img_dir, lab_dir = data / "images" / var, data / "labels" / var
        files = sorted(p for p in img_dir.glob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        if not files:
            raise ApplianceError(f"{img_dir}: no images (expected the validation variant {var}; "
                                 f"make the dataset with `appliance dataset synth`)")
        files = files[:limit] if limit else files
        preds, truths = [], []
        t0 = time.perf_counter()
        for i in range(0, len(files), views):
            ims = [cv2.imread(str(f)) for f in files[i:i + views]]
            for f, im, dets in zip(files[i:i + views], ims, detector.detect(ims)):
                preds.append(predictions(dets))
                hw = im.shape[:2] if im is not None else (480, 640)
                truths.append(read_labels(lab_dir / (f.stem + ".txt"), hw))
        r = score(preds, truths, sigmas, nc, conf_threshold, symmetric_jaws=symmetric_jaws)
        r["images"] = len(files)
        r["seconds"] = round(time.perf_counter() - t0, 2)
        result["variants"][var] = r
    return result


def table(result: dict, names: dict[int, str] | None = None) -> str:
    """A text table shaped like the paper's Table II: variants x (box, pose) x (P, R, mAP50, mAP50-95)."""
    head = (f"{'variant':<8}{'class':<9}| {'box P':>6} {'R':>6} {'mAP50':>6} {'50-95':>6} "
            f"| {'pose P':>6} {'R':>6} {'mAP50':>6} {'50-95':>6} | {'jaw px':>6} {'wrist':>6}")
    lines = [head, "-" * len(head)]
    for var, r in result["variants"].items():
        classes = [("all", r["box"], r["pose"])]
        for c in r["box"]["per_class"]:
            label = (names or {}).get(int(c), str(c))
            classes.append((label, r["box"]["per_class"][c], r["pose"]["per_class"][c]))
        for j, (label, b, p) in enumerate(classes):
            px = (f"{r['median_px']['jaw_px']:6.2f} {r['median_px']['wrist_px']:6.2f}" if j == 0 else "")
            lines.append(f"{var if j == 0 else '':<8}{label:<9}| "
                         + " ".join(f"{b[k]:6.3f}" for k in ("precision", "recall", "map50", "map50_95"))
                         + " | " + " ".join(f"{p[k]:6.3f}" for k in ("precision", "recall", "map50", "map50_95"))
                         + f" | {px}")
    lines.append(f"P and R at confidence > {result.get('conf_threshold', '?')} and IoU/OKS 0.5; "
                 f"OKS k = {result['sigmas']}; jaw/wrist: median error of matched graspers, px")
    for var, r in result["variants"].items():
        if "box_best_f1" in r:
            b, p = r["box_best_f1"], r["pose_best_f1"]
            lines.append(f"{var} at the best-F1 confidence (as Ultralytics' val reports P, R): box P {b['precision']:.3f} "
                         f"R {b['recall']:.3f} (conf {b['conf']}), pose P {p['precision']:.3f} "
                         f"R {p['recall']:.3f} (conf {p['conf']})")
    for var, r in result["variants"].items():
        for c, bins in r.get("box_recall_by_size", {}).items():
            label = (names or {}).get(int(c), str(c))
            cells = ", ".join(f"{b['side_px'][0]}-{b['side_px'][1] or ''} px {b['recall']:.2f} ({b['n_gt']})"
                              for b in bins)
            lines.append(f"{var} {label} box recall by labelled size (side, recall (labelled)): {cells}")
    return "\n".join(lines)
