"""Our decoder against Ultralytics' own predictor on the same ONNX model and frames.

Needs the training extra: ``.venv-train/bin/python -m pytest tests/test_detect_ultralytics.py``
(skipped in the runtime venv). Same detections (class, count), boxes and keypoints
within 0.5 px, scores within 1e-3.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATASET = REPO / "runs" / "dataset"
TOL_PX = 0.5


@pytest.fixture(scope="module")
def model() -> Path:
    path = Path(os.environ.get("EASYVIS_TEST_MODEL", REPO / "models" / "easyvis-pose.onnx"))
    if not path.is_file():
        pytest.skip(f"no exported pose model at {path} (set EASYVIS_TEST_MODEL to test another export)")
    return path


@pytest.fixture(scope="module")
def yolo(model, tmp_path_factory):
    if "YOLO_CONFIG_DIR" not in os.environ:  # keep Ultralytics' settings out of the home folder
        os.environ["YOLO_CONFIG_DIR"] = str(tmp_path_factory.mktemp("ultralytics"))
    os.environ.setdefault("YOLO_OFFLINE", "1")
    ultralytics = pytest.importorskip("ultralytics", reason="ultralytics not installed: run from .venv-train")
    return ultralytics.YOLO(str(model), task="pose")


def _frames(n_per_variant: int = 5):
    frames = []
    for var in ("S1", "S2", "S3", "S4"):
        files = sorted((DATASET / "images" / var).glob("*.jpg"))[:n_per_variant]
        frames += [cv2.imread(str(f)) for f in files]
    if not frames:
        pytest.skip(f"no validation images under {DATASET}")
    return frames


@pytest.mark.parametrize("conf", [0.35, 0.05])
def test_same_detections_as_ultralytics(model, yolo, conf):
    from appliance.detect.model import Detector

    frames = _frames()
    det = Detector(model, conf_threshold=conf, iou_threshold=0.6, max_det=300)
    iou = det.iou_threshold
    ours = []
    for i in range(0, len(frames), 5):
        ours += det.detect(frames[i:i + 5])
    stock = yolo.predict(frames, imgsz=list(det.input_hw), conf=conf, iou=iou, device="cpu",
                         verbose=False, batch=5)
    worst, n = 0.0, 0
    for view, (r, mine) in enumerate(zip(stock, ours)):
        boxes, kpts = r.boxes.xyxy.numpy(), r.keypoints.data.numpy()
        cls, scores = r.boxes.cls.numpy().astype(int), r.boxes.conf.numpy()
        used = set()
        for j in range(len(boxes)):
            cand = [i for i, d in enumerate(mine) if i not in used and d.cls == cls[j]]
            dist = [np.abs(mine[i].box - boxes[j]).max() for i in cand]
            if not cand or min(dist) > TOL_PX:
                # Only a detection on the threshold may differ (float rounding of the input).
                assert abs(scores[j] - conf) < 1e-3, f"view {view}: stock detection {j} has no match"
                continue
            i = cand[int(np.argmin(dist))]
            used.add(i)
            d = mine[i]
            worst = max(worst, float(np.abs(d.box - boxes[j]).max()),
                        float(np.abs(d.keypoints - kpts[j, :, :2]).max()))
            assert abs(d.score - scores[j]) < 1e-3
            np.testing.assert_allclose(d.kpt_conf, kpts[j, :, 2], atol=1e-3)
            n += 1
        extra = [d for i, d in enumerate(mine) if i not in used]
        assert all(abs(d.score - conf) < 1e-3 for d in extra), f"view {view}: we found more"
    assert n > 0, "no detections to compare"
    assert worst <= TOL_PX, f"max difference {worst:.4f} px over {n} detections"
    print(f"conf {conf}: {n} detections, max box/keypoint difference {worst:.5f} px")
