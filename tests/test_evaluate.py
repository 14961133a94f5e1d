"""Detector evaluation: IoU, OKS, AP on hand-made cases, and our OKS/box mAP against pycocotools."""
from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from appliance.lab.evaluate import (THRESHOLDS, Objects, box_iou, coco_ap, greedy_match, oks, read_labels, score,
                                table)

K = np.array([0.025, 0.025, 0.025, 0.05])


def _obj(cls, box, kpts, score=None):
    return Objects(np.asarray(cls, int), np.asarray(box, float).reshape(-1, 4),
                   np.asarray(kpts, float).reshape(len(cls), 4, 3),
                   None if score is None else np.asarray(score, float))


def test_box_iou_known():
    a = np.array([[0, 0, 10, 10]], float)
    b = np.array([[5, 0, 15, 10], [0, 0, 10, 10], [20, 20, 30, 30], [0, 0, 0, 0]], float)
    np.testing.assert_allclose(box_iou(a, b), [[1 / 3, 1, 0, 0]])
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 4)


def test_oks_is_the_paper_formula():
    gt = np.array([[[10, 10, 2], [20, 10, 2], [15, 20, 1], [0, 0, 0]]], float)   # shaft outside (v = 0)
    area = np.array([100.0 * 50.0])
    d = np.array([1.0, 2.0, 3.0, 40.0])
    pred = gt[:, :, :2] + np.stack([d, np.zeros(4)], 1)
    want = np.mean([np.exp(-d[i] ** 2 / (2 * area[0] * K[i] ** 2)) for i in range(3)])
    np.testing.assert_allclose(oks(pred, gt, area, K), [[want]], rtol=1e-12)
    np.testing.assert_allclose(oks(gt[:, :, :2], gt, area, K), [[1.0]])


def test_oks_jaw_swap():
    gt = np.array([[[10, 10, 2], [30, 10, 2], [20, 30, 2], [20, 60, 2]]], float)
    pred = gt[:, [1, 0, 2, 3], :2]
    area = np.array([40.0 * 60.0])
    assert oks(pred, gt, area, K)[0, 0] < 0.6
    np.testing.assert_allclose(oks(pred, gt, area, K, swaps=[(0, 1)]), [[1.0]])


def test_oks_per_class_constants_broadcast():
    gt = np.array([[[10, 10, 2]] * 4, [[50, 50, 2]] * 4], float)
    pred = np.array([[[11, 10]] * 4], float)
    area = np.array([100.0, 100.0])
    k = np.array([[0.1] * 4, [0.2] * 4])
    np.testing.assert_allclose(oks(pred, gt, area, k)[0, 0], np.exp(-1 / (2 * 100 * 0.01)))


def test_ap_hand_cases():
    # One gt: a false positive above a true positive -> precision 1/2 at every recall point.
    tp = np.array([[False, True]])
    np.testing.assert_allclose(coco_ap(np.array([0.9, 0.8]), tp, np.zeros_like(tp), 1), [0.5])
    # Two gt, one found first: precision 1 up to recall 0.5, then nothing -> 51 of 101 points.
    tp = np.array([[True, False]])
    np.testing.assert_allclose(coco_ap(np.array([0.9, 0.8]), tp, np.zeros_like(tp), 2), [51 / 101])
    assert np.isnan(coco_ap(np.zeros(0), np.zeros((1, 0), bool), np.zeros((1, 0), bool), 0)[0])


def test_greedy_match_prefers_best_unmatched():
    sim = np.array([[0.6, 0.9], [0.95, 0.55]])
    m, ig = greedy_match(sim, np.zeros(2, bool), np.array([0.5, 0.8]))
    assert m.tolist() == [[1, 0], [1, 0]] and not ig.any()
    m, ig = greedy_match(np.array([[0.9, 0.8]]), np.array([True, False]), np.array([0.5]))
    assert m.tolist() == [[1]] and not ig.any()        # a non-ignored gt wins over a better ignored one


def _scene():
    kp = [[10, 10, 2], [30, 10, 2], [20, 40, 2], [20, 90, 1]]
    gt = _obj([0, 1], [[0, 0, 40, 100], [60, 60, 70, 70]], [kp, [[65, 65, 2]] * 4])
    return gt, kp


def test_score_perfect_and_box_offset():
    gt, kp = _scene()
    pred = _obj([0, 1], gt.box, gt.kpts, [0.9, 0.8])
    r = score([pred], [gt], K, 2, conf_threshold=0.35)
    for kind in ("box", "pose"):
        assert r[kind]["precision"] == r[kind]["recall"] == 1.0
        assert r[kind]["map50"] == pytest.approx(1.0) and r[kind]["map50_95"] == pytest.approx(1.0)
    assert r["median_px"]["jaw_px"] == 0 and r["median_px"]["wrist_px"] == 0 and r["median_px"]["bean_px"] == 0
    # A grasper box with IoU 0.72 is a hit at 0.50..0.70 (5 of 10 thresholds).
    shifted = _obj([0], [[0, 0, 40, 72]], [kp], [0.9])
    r = score([shifted], [gt.take(gt.cls == 0)], K, 2, conf_threshold=0.35)
    assert r["box"]["per_class"][0]["map50"] == pytest.approx(1.0)
    assert r["box"]["per_class"][0]["map50_95"] == pytest.approx(0.5)
    assert r["box"]["map50_95"] == pytest.approx(0.5)            # the bean class has no gt: left out


def test_score_threshold_jaw_order_and_pixel_errors():
    gt, kp = _scene()
    swapped = np.array(kp, float)[[1, 0, 2, 3]]
    swapped[2, 1] += 3.0                                          # wrist 3 px off
    pred = _obj([0, 0, 1], [gt.box[0], [100, 100, 140, 200], gt.box[1]],
                [swapped, swapped, gt.kpts[1]], [0.9, 0.2, 0.3])
    r = score([pred], [gt], K, 2, conf_threshold=0.35)
    assert r["median_px"]["jaw_px"] == 0.0 and r["median_px"]["wrist_px"] == pytest.approx(3.0)
    assert r["box"]["per_class"][0]["precision"] == 1.0           # the 0.2 false positive is below 0.35
    assert r["box"]["per_class"][1]["recall"] == 0.0               # the bean at 0.3 is below 0.35
    assert r["box"]["per_class"][1]["map50"] == pytest.approx(1.0)               # but it ranks first for AP
    # recall by the labelled box's side: the 40x100 grasper (63 px) found, the 10 px bean not
    assert r["box_recall_by_size"][0] == [{"side_px": [32, 64], "n_gt": 1, "recall": 1.0}]
    assert r["box_recall_by_size"][1] == [{"side_px": [8, 16], "n_gt": 1, "recall": 0.0}]
    s = score([pred], [gt], K, 2, conf_threshold=0.35, symmetric_jaws=False)
    assert s["pose"]["per_class"][0]["map50"] < r["pose"]["per_class"][0]["map50"]
    # best F1 over one shared threshold: above 0.2 and at most 0.29 keeps the bean at 0.3 and
    # drops the false grasper at 0.2: P = R = 1 for both classes; the first such is 0.2 (> 0.2)
    b = r["box_best_f1"]
    assert (b["conf"], b["precision"], b["recall"], b["f1"]) == (0.2, 1.0, 1.0, 1.0)


def test_read_labels(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("0 0.5 0.5 0.25 0.5 0.5 0.5 2 0.25 0.25 1 0 0 0 1 1 2\n")
    o = read_labels(p, (480, 640))
    np.testing.assert_allclose(o.box, [[240, 120, 400, 360]])
    np.testing.assert_allclose(o.kpts[0], [[320, 240, 2], [160, 120, 1], [0, 0, 0], [640, 480, 2]])
    assert read_labels(tmp_path / "none.txt", (480, 640)).cls.size == 0


def test_table_shape():
    gt, _ = _scene()
    r = score([_obj([0, 1], gt.box, gt.kpts, [0.9, 0.8])], [gt], K, 2, conf_threshold=0.35)
    text = table({"variants": {"S1": r, "S4": r}, "sigmas": K.tolist(), "conf_threshold": 0.35},
                 {0: "grasper", 1: "bean"})
    lines = text.splitlines()
    assert "box P" in lines[0] and "pose P" in lines[0]
    assert lines[2].startswith("S1") and "grasper" in lines[3] and lines[5].startswith("S4")
    assert "S4 bean box recall by labelled size (side, recall (labelled)): 8-16 px 1.00 (1)" in lines


# -- against pycocotools ---------------------------------------------------------------------------
def _random_set(seed: int, n_images: int = 40):
    """Ground truth and noisy predictions: misses, duplicates, false positives, a gt without visible keypoints."""
    rng = np.random.default_rng(seed)
    truths, preds = [], []
    for i in range(n_images):
        cls, boxes, kps = [], [], []
        for c, n in ((0, rng.integers(0, 3)), (1, rng.integers(0, 5))):
            for _ in range(n):
                w, h = (rng.uniform(60, 250), rng.uniform(60, 250)) if c == 0 else rng.uniform(12, 30, 2)
                x0, y0 = rng.uniform(0, 640 - w), rng.uniform(0, 480 - h)
                if c == 0:
                    pts = np.stack([rng.uniform(x0, x0 + w, 4), rng.uniform(y0, y0 + h, 4)], 1)
                    v = rng.choice([0, 1, 2], 4, p=[0.15, 0.25, 0.6])
                    if rng.random() < 0.05:
                        v[:] = 0
                else:
                    pts = np.tile([x0 + w / 2, y0 + h / 2], (4, 1))
                    v = np.full(4, 2)
                pts = np.where(v[:, None] > 0, pts, 0.0)
                cls.append(c)
                boxes.append([x0, y0, x0 + w, y0 + h])
                kps.append(np.concatenate([pts, v[:, None]], 1))
        gt = Objects(np.array(cls, int), np.array(boxes).reshape(-1, 4), np.array(kps).reshape(-1, 4, 3))
        pc, pb, pk = [], [], []
        for j in range(len(cls)):
            for _ in range(1 if rng.random() < 0.85 else (0 if rng.random() < 0.5 else 2)):
                b = np.array(boxes[j])
                size = max(b[2] - b[0], b[3] - b[1])
                b = b + rng.normal(0, 0.04 * size, 4)
                k = kps[j][:, :2] + rng.normal(0, 0.015 * np.sqrt((b[2] - b[0]) * (b[3] - b[1])), (4, 2))
                if cls[j] == 0 and rng.random() < 0.5:
                    k = np.where(kps[j][:, 2:] > 0, k, rng.uniform(0, 400, (4, 2)))
                pc.append(cls[j])
                pb.append(b)
                pk.append(np.concatenate([k, rng.uniform(0.1, 1, (4, 1))], 1))
        for _ in range(rng.integers(0, 3)):                      # false positives
            x0, y0 = rng.uniform(0, 500), rng.uniform(0, 380)
            pc.append(int(rng.integers(0, 2)))
            pb.append([x0, y0, x0 + rng.uniform(15, 120), y0 + rng.uniform(15, 100)])
            pk.append(np.concatenate([rng.uniform([x0, y0], [x0 + 100, y0 + 100], (4, 2)), np.ones((4, 1))], 1))
        preds.append(Objects(np.array(pc, int), np.array(pb).reshape(-1, 4), np.array(pk).reshape(-1, 4, 3),
                             rng.uniform(0.01, 1, len(pc))))
        truths.append(gt)
    return preds, truths


def _coco(preds, truths, iou_type: str, sigmas):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, dets = [], [], []
    for i, (p, g) in enumerate(zip(preds, truths)):
        images.append({"id": i + 1, "width": 640, "height": 480})
        for c, b, k in zip(g.cls, g.box, g.kpts):
            w, h = b[2] - b[0], b[3] - b[1]
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": int(c) + 1, "iscrowd": 0,
                         "bbox": [b[0], b[1], w, h], "area": w * h, "keypoints": k.ravel().tolist(),
                         "num_keypoints": int((k[:, 2] > 0).sum())})
        for c, b, k, s in zip(p.cls, p.box, p.kpts, p.score):
            d = {"image_id": i + 1, "category_id": int(c) + 1, "score": float(s)}
            if iou_type == "bbox":
                d["bbox"] = [b[0], b[1], b[2] - b[0], b[3] - b[1]]
            else:
                d["keypoints"] = k.ravel().tolist()
            dets.append(d)
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns,
                      "categories": [{"id": 1, "name": "grasper"}, {"id": 2, "name": "bean"}]}
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(dets), iou_type)
        ev.params.maxDets = [100]
        if iou_type == "keypoints":
            ev.params.kpt_oks_sigmas = np.asarray(sigmas) / 2     # COCO's (2 sigma)^2 = our k^2
        ev.params.areaRng, ev.params.areaRngLbl = [[0, 1e10]], ["all"]
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"][:, :, :, 0, 0]                  # (T, R, classes)
    per_class = [(prec[0, :, c].mean(), prec[:, :, c].mean()) for c in range(prec.shape[2])]
    return per_class, prec[0][prec[0] > -1].mean(), prec[prec > -1].mean()


@pytest.mark.parametrize("seed", [0, 1])
def test_map_equals_pycocotools(seed):
    pytest.importorskip("pycocotools")
    preds, truths = _random_set(seed)
    ours = score(preds, truths, K, 2, conf_threshold=0.35, symmetric_jaws=False)
    for kind, iou_type in (("box", "bbox"), ("pose", "keypoints")):
        per_class, map50, map50_95 = _coco(preds, truths, iou_type, K)
        assert ours[kind]["map50"] == pytest.approx(map50, abs=1e-9), kind
        assert ours[kind]["map50_95"] == pytest.approx(map50_95, abs=1e-9), kind
        for c, (m50, m) in enumerate(per_class):
            assert ours[kind]["per_class"][c]["map50"] == pytest.approx(m50, abs=1e-9)
            assert ours[kind]["per_class"][c]["map50_95"] == pytest.approx(m, abs=1e-9)
    assert 0.2 < ours["pose"]["map50_95"] < 0.95                  # a case that is not trivially 0 or 1
    assert len(THRESHOLDS) == 10


def test_register_eval_and_bench_commands():
    import argparse

    from appliance.cli import bench_eval, eval_detector

    p = argparse.ArgumentParser(prog="appliance")
    sub = p.add_subparsers(dest="command", required=True)
    eval_detector.register(sub)
    bench_eval.register_bench_detector(sub)
    a = p.parse_args(["eval", "detector", "--data", "runs/dataset", "--model", "m.onnx", "--out", "e.json"])
    assert a.func is eval_detector.cmd_eval_detector and a.model == "m.onnx" and a.variants == ["S1", "S2", "S3", "S4"]
    a = p.parse_args(["bench", "detector", "--sets", "30"])
    assert a.func is bench_eval.cmd_bench_detector and a.sets == 30
