"""The pose detector: decode, letterbox mapping, batching and bad input.

Two kinds of model: tiny ONNX graphs written here byte by byte (no ``onnx``
package needed, and nothing it could rewrite: detect/graph.py) whose output is a fixed, known prediction, so the
decode is checked exactly; and the shipped model ``models/easyvis-pose.onnx``
(skipped when absent; ``EASYVIS_TEST_MODEL=path`` points the tests at another
export, e.g. a checkpoint during training).
"""
from __future__ import annotations

import json
import os
import struct
import functools
from pathlib import Path

import cv2
import numpy as np
import pytest

from appliance.detect.model import Detection, Detector, Letterbox, nms, rect_input
from appliance.errors import ModelError

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "easyvis-pose.onnx"
DATASET = REPO / "runs" / "dataset-h"


# -- a minimal ONNX writer (protobuf by hand): enough for Constant-output test models --------------
def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _f(field: int, value) -> bytes:
    if isinstance(value, int):
        return _varint(field << 3) + _varint(value)
    value = value.encode() if isinstance(value, str) else value
    return _varint(field << 3 | 2) + _varint(len(value)) + value


def _tensor(name: str, arr: np.ndarray) -> bytes:
    dtype = {np.float32: 1, np.int64: 7}[arr.dtype.type]
    return b"".join(_f(1, int(d)) for d in arr.shape) + _f(2, dtype) + _f(8, name) + _f(9, arr.tobytes())


def _value_info(name: str, dims) -> bytes:
    shape = b"".join(_f(1, _f(1, d) if isinstance(d, int) else _f(2, d)) for d in dims)
    return _f(1, name) + _f(2, _f(1, _f(1, 1) + _f(2, shape)))


def _node(op: str, inputs, outputs, **attrs) -> bytes:
    """A node; an int attribute as INT, a list as INTS."""
    a = b"".join(_f(5, _f(1, k) + (_f(3, v) + _f(20, 2) if isinstance(v, int)
                                   else b"".join(_f(8, i) for i in v) + _f(20, 7))) for k, v in attrs.items())
    return b"".join(_f(1, i) for i in inputs) + b"".join(_f(2, o) for o in outputs) + _f(4, op) + a


def fixed_output_model(path: Path, pred: np.ndarray, meta: dict[str, str],
                       input_dims=("batch", 3, "height", "width")) -> Path:
    """An ONNX model whose output0 is ``pred`` (1, C, A) repeated over the batch, with metadata ``meta``."""
    c, a = pred.shape[1:]
    graph = (_f(1, _node("ReduceMean", ["images"], ["m"], axes=[1, 2, 3], keepdims=0))
             + _f(1, _node("Reshape", ["m", "shape"], ["m3"]))
             + _f(1, _node("Mul", ["m3", "zero"], ["z"]))
             + _f(1, _node("Add", ["z", "pred"], ["output0"]))
             + _f(2, "fixed")
             + _f(5, _tensor("shape", np.array([-1, 1, 1], np.int64)))
             + _f(5, _tensor("zero", np.zeros((), np.float32)))
             + _f(5, _tensor("pred", pred.astype(np.float32)))
             + _f(11, _value_info("images", input_dims))
             + _f(12, _value_info("output0", (input_dims[0], c, a))))
    model = (_f(1, 8) + _f(2, "tests") + _f(7, graph) + _f(8, _f(1, "") + _f(2, 17))
             + b"".join(_f(14, _f(1, k) + _f(2, v)) for k, v in meta.items()))
    path.write_bytes(model)
    return path


POSE_META = {"task": "pose", "kpt_shape": "[4, 3]", "names": "{0: 'grasper', 1: 'bean'}",
             "imgsz": "[256, 320]", "stride": "32", "batch": "1"}


def _anchor(box, scores, kpts):
    return np.concatenate([box, scores, np.asarray(kpts, float).ravel()])


# Input pixels of a 256x320 input; a 640x480 frame sits at scale 0.5 with 8 px of padding on top.
ANCHORS = np.stack([
    _anchor([160, 128, 100, 80], [0.9, 0.1], [[150, 120, .9], [170, 120, .8], [160, 140, .7], [160, 100, .6]]),
    _anchor([162, 130, 100, 80], [0.8, 0.1], [[0, 0, .1]] * 4),                 # a duplicate: NMS drops it
    _anchor([60, 60, 10, 10], [0.05, 0.7], [[60, 60, .9]] * 4),                  # a bean
    _anchor([160, 128, 100, 80], [0.1, 0.6], [[160, 128, .5]] * 4),             # a bean on the grasper: kept
    _anchor([250, 200, 30, 30], [0.2, 0.3], [[250, 200, .5]] * 4),              # below the threshold
    _anchor([300, 4, 20, 10], [0.5, 0.0], [[300, 2, .5]] * 4),                  # reaches into the padding
], 1)[None]


@pytest.fixture(scope="module")
def fixed(tmp_path_factory) -> Path:
    return fixed_output_model(tmp_path_factory.mktemp("m") / "fixed.onnx", ANCHORS, POSE_META)


def _frame(h=480, w=640, seed=0):
    """A textured frame (a uniform one counts as blank and is not run)."""
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _img_px(x, y):
    return 2.0 * x, 2.0 * (y - 8)


def test_rect_input_and_letterbox_match_ultralytics_rounding():
    assert rect_input((480, 640), (320, 320), 32) == (256, 320)
    assert rect_input((480, 640), (256, 320), 32) == (256, 320)
    assert rect_input((720, 1280), (320, 320), 32) == (192, 320)
    lb = Letterbox.fit((480, 640), (256, 320))
    assert (lb.nh, lb.nw, lb.top, lb.left) == (240, 320, 8, 0)
    lb = Letterbox.fit((720, 1280), (256, 320))
    assert (lb.nh, lb.nw, lb.top, lb.left) == (180, 320, 38, 0)


def test_nms_drops_overlaps_above_threshold_only():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [5, 0, 15, 10]], float)
    keep = nms(boxes, np.array([0.9, 0.8, 0.7, 0.6]), 0.6, 100)
    assert keep.tolist() == [0, 2, 3]          # IoU(0, 3) = 1/3 stays
    assert nms(boxes, np.array([0.9, 0.8, 0.7, 0.6]), 0.6, 1).tolist() == [0]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5, 10).size == 0


def test_nms_of_a_few_boxes_at_once_equals_one_box_at_a_time():
    """boxes.nms takes every pair's IoU at once up to MATRIX_NMS candidates, one box at a time beyond:
    the same boxes, in the same order, either way (ties in score included)."""
    from appliance.detect.boxes import _nms_loop

    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 40, 300):
        for _ in range(20):
            c, wh = rng.random((n, 2)) * 200, rng.random((n, 2)) * 40 + 5
            boxes, scores = np.concatenate([c - wh / 2, c + wh / 2], 1), rng.random(n).round(2)
            for max_det in (1, 5, 100):
                want = _nms_loop(boxes, np.argsort(-scores, kind="stable"), 0.5, max_det)
                assert nms(boxes, scores, 0.5, max_det).tolist() == want.tolist()


def test_decode_known_prediction_in_image_pixels(fixed):
    det = Detector(fixed, conf_threshold=0.35, iou_threshold=0.6)
    assert det.input_hw == (256, 320) and det.provider == "CPUExecutionProvider"
    (dets,) = det.detect([_frame()])
    assert [(d.cls, round(d.score, 3)) for d in dets] == [(0, 0.9), (1, 0.7), (1, 0.6), (0, 0.5)]
    g = dets[0]
    x0, y0 = _img_px(110, 88)
    x1, y1 = _img_px(210, 168)
    np.testing.assert_allclose(g.box, [x0, y0, x1, y1], atol=1e-4)
    np.testing.assert_allclose(g.keypoints, [_img_px(150, 120), _img_px(170, 120), _img_px(160, 140),
                                             _img_px(160, 100)], atol=1e-4)
    np.testing.assert_allclose(g.kpt_conf, [0.9, 0.8, 0.7, 0.6], atol=1e-6)
    assert g.box.shape == (4,) and g.keypoints.shape == (4, 2) and g.kpt_conf.shape == (4,)
    with pytest.raises(ValueError):
        g.box[0] = 1                           # read-only
    edge = dets[3]                             # clipped at the top edge of the image
    assert edge.box[1] == 0 and edge.keypoints[0, 1] == 0


def test_views_batch_and_none(fixed):
    det = Detector(fixed)
    frame = _frame()
    out = det.detect([None, frame, None, frame])
    assert len(out) == 4 and out[0] == [] and out[2] == []
    assert len(out[1]) == len(out[3]) == 4
    assert det.detect([None, None]) == [[], []]
    assert det.detect([]) == []


def test_batch_is_not_allocated_per_frame(fixed):
    det = Detector(fixed)
    frames = [_frame(seed=i) for i in range(5)]
    frames[2] = np.full((480, 640, 3), 40, np.uint8)
    frames[2][0, 0] = 255                      # not blank
    det.detect(frames)
    batch = det._batch
    for _ in range(3):
        det.detect(frames)
        det.detect(frames[:3])
    assert det._batch is batch and batch.shape == (5, 3, 256, 320)
    # The letterbox wrote the views where Ultralytics would: grey 114 padding, RGB/255 inside.
    np.testing.assert_allclose(batch[2, :, :8], 114 / 255, atol=1e-6)
    np.testing.assert_allclose(batch[2, :, 100:200, 100:200], 40 / 255, atol=1e-6)


def test_other_frame_size_maps_back(fixed):
    det = Detector(fixed)
    (dets,) = det.detect([_frame(720, 1280)])
    # 1280x720 -> 320x180 at top 38: image = (input - (0, 38)) * 4
    np.testing.assert_allclose(dets[0].box, [110 * 4, (88 - 38) * 4, 210 * 4, (168 - 38) * 4], atol=1e-3)


@pytest.mark.parametrize("frame, reason", [
    (np.zeros((480, 640, 3), np.float32), "dtype float32"),
    (np.zeros((480, 640), np.uint8), "shape (480, 640)"),
    (np.zeros((480, 640, 4), np.uint8), "shape (480, 640, 4)"),
    (np.zeros((0, 640, 3), np.uint8), "shape (0, 640, 3)"),
    ("not a frame", "not an array"),
    (np.zeros((480, 640, 3), np.uint8), "blank frame"),
    (np.full((480, 640, 3), 250, np.uint8), "blank frame"),
])
def test_bad_frame_gives_empty_result_not_an_exception(fixed, frame, reason, caplog):
    det = Detector(fixed)
    good = _frame()
    out = det.detect([good, frame, good])
    assert out[1] == [] and len(out[0]) == len(out[2]) == 4
    assert any(reason in r for r in det.rejected)
    assert any(reason in rec.getMessage() for rec in caplog.records)


def test_non_contiguous_frame_is_fine(fixed):
    det = Detector(fixed)
    big = _frame(480, 1280)
    (dets,) = det.detect([big[:, ::2]])
    assert len(dets) == 4


def test_fixed_batch_model_runs_in_chunks(tmp_path):
    m = fixed_output_model(tmp_path / "b1.onnx", ANCHORS, POSE_META, input_dims=(1, 3, 256, 320))
    det = Detector(m)
    out = det.detect([_frame()] * 3)
    assert [len(v) for v in out] == [4, 4, 4]


def test_missing_model_file(tmp_path):
    with pytest.raises(ModelError, match=r"nope\.onnx: model file not found"):
        Detector(tmp_path / "nope.onnx")


def test_corrupt_model_file(tmp_path, fixed):
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(os.urandom(3000))
    with pytest.raises(ModelError, match=r"corrupt\.onnx: not a readable ONNX model"):
        Detector(bad)
    trunc = tmp_path / "truncated.onnx"
    trunc.write_bytes(fixed.read_bytes()[:200])
    with pytest.raises(ModelError, match="truncated.onnx"):
        Detector(trunc)


def test_wrong_keypoint_count(tmp_path):
    pred = np.zeros((1, 4 + 2 + 17 * 3, 6), np.float32)
    m = fixed_output_model(tmp_path / "coco17.onnx", pred, {**POSE_META, "kpt_shape": "[17, 3]"})
    with pytest.raises(ModelError, match=r"coco17\.onnx: model has kpt_shape \[17, 3\].*needs \[4, 3\]"):
        Detector(m)


def test_not_a_pose_model(tmp_path):
    meta = {k: v for k, v in POSE_META.items() if k != "kpt_shape"}
    m = fixed_output_model(tmp_path / "det.onnx", np.zeros((1, 6, 6)), {**meta, "task": "detect"})
    with pytest.raises(ModelError, match=r"det\.onnx: not a pose model"):
        Detector(m)


def test_output_shape_disagrees_with_metadata(tmp_path):
    m = fixed_output_model(tmp_path / "odd.onnx", np.zeros((1, 20, 6)), POSE_META)
    with pytest.raises(ModelError, match=r"odd\.onnx: output output0 has shape .* expected \[B, 18, A\]"):
        Detector(m)


def test_other_class_names(tmp_path):
    m = fixed_output_model(tmp_path / "names.onnx", ANCHORS, {**POSE_META, "names": "{0: 'bean', 1: 'grasper'}"})
    with pytest.raises(ModelError, match="names.onnx: model classes"):
        Detector(m)


def test_providers_in_order_using_those_present(fixed):
    det = Detector(fixed, providers=["TensorrtExecutionProvider", "CUDAExecutionProvider",
                                     "CPUExecutionProvider"])
    assert det.provider in ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        assert det.provider == "CPUExecutionProvider"
    with pytest.raises(ModelError, match="unknown execution provider"):
        Detector(fixed, providers=["OpenVINOExecutionProviderX"])


def test_from_config(fixed):
    from appliance.config import Detector as DetectorConfig

    cfg = DetectorConfig(model="fixed.onnx", conf_threshold=0.65, threads=1)
    det = Detector.from_config(cfg, lambda p: fixed.parent / p)
    assert det.conf_threshold == 0.65 and det.path == fixed
    assert [d.score for d in det.detect([_frame()])[0]] == [pytest.approx(0.9),
                                                                                       pytest.approx(0.7)]


def _det(box, kps, conf=(0.9, 0.9, 0.9, 0.9), cls=0, score=0.8):
    return Detection(cls, score, np.asarray(box, float), np.asarray(kps, float), np.asarray(conf, float))


def test_refine_merge_takes_the_window_inside_and_keeps_the_rest():
    from appliance.detect.windows import merge_refined as _merge

    first = _det([300, 200, 420, 300], [[400, 290], [410, 280], [350, 250], [305, 205]], (0.5,) * 4)
    # window at (200, 150) of size 320x256 (W x H); its view of the grasper, in window pixels:
    far = _det([0, 0, 20, 20], [[1, 1]] * 4)
    near = _det([101, 52, 219, 149], [[201.5, 139.0], [209.0, 131.0], [151.0, 99.0], [0.5, 50.0]],
                (0.8, 0.7, 0.6, 0.4))
    m = _merge(first, [far, near], 200, 150, 320, 256, (480, 640))
    np.testing.assert_allclose(m.box, [301, 202, 419, 299])
    np.testing.assert_allclose(m.keypoints, [[401.5, 289.0], [409.0, 281.0], [351.0, 249.0],
                                             [305.0, 205.0]])         # the shaft point sat on the window's edge
    np.testing.assert_allclose(m.kpt_conf, [0.8, 0.7, 0.6, 0.5])
    assert m.cls == 0 and m.score == 0.8 and not m.keypoints.flags.writeable
    # the window's box ends at its left edge, inside the frame: that side is the first pass's
    cut = _det([0, 52, 219, 149], near.keypoints, near.kpt_conf)
    np.testing.assert_allclose(_merge(first, [cut], 200, 150, 320, 256, (480, 640)).box, [300, 202, 419, 299])
    # ... but at the frame's own edge (window at x 0) it is real
    np.testing.assert_allclose(_merge(_det([0, 200, 120, 300], first.keypoints), [cut], 0, 150, 320, 256,
                                      (480, 640)).box[0], 0)
    # nothing that overlaps: the first pass stands
    assert _merge(first, [far], 200, 150, 320, 256, (480, 640)) is first


def test_refine_runs_one_more_batch_and_maps_windows_back(fixed):
    # The fixed model predicts the same in every window: its grasper, in window pixels, is near
    # the first pass's head, so its keypoints (offset by the window's corner) replace them.
    plain, refined = Detector(fixed), Detector(fixed, refine=True)
    frames = [_frame(seed=i) for i in range(3)]
    a, b = plain.detect(frames), refined.detect(frames)
    for va, vb in zip(a, b):
        assert [(d.cls, d.score) for d in va] == [(d.cls, d.score) for d in vb]
        # first grasper: box centre (320, 240) -> window 320x256 at (160, 112)
        np.testing.assert_allclose(vb[0].keypoints, [[310, 232], [330, 232], [320, 252], [320, 212]])
        np.testing.assert_allclose(vb[0].box, [270, 200, 370, 280])
        np.testing.assert_allclose(va[0].keypoints, [_img_px(150, 120), _img_px(170, 120),
                                                     _img_px(160, 140), _img_px(160, 100)])
        for x, y in zip(va[1:], vb[1:]):
            if x.cls == 1:                     # beans keep the first pass
                np.testing.assert_allclose(x.keypoints, y.keypoints)
    assert ("windows", 6) in refined._bound and refined._windows.shape == (6, 3, 256, 320)
    assert "refine" in repr(refined) and "refine" not in repr(plain)
    # a frame smaller than the window is not refined (and does not fail)
    small = _frame(200, 300)
    np.testing.assert_allclose(refined.detect([small])[0][0].keypoints, plain.detect([small])[0][0].keypoints)


def test_windows_are_placed_inside_the_frame_and_batched(fixed):
    det = Detector(fixed, window_hw=(128, 160))
    frame = _frame()
    out = det.detect_windows([frame, None, frame], [(0, 10, 10), (1, 300, 200), (2, 630, 470), (0, 320, 240)])
    assert [(x0, y0) for x0, y0, _ in out] == [(0, 0), (0, 0), (480, 352), (240, 176)]
    assert out[1][2] == [] and len(out[0][2]) == 4 and det._windows.shape == (3, 3, 128, 160)
    # window pixels: the fixed prediction, not rescaled
    np.testing.assert_allclose(out[0][2][0].keypoints[0], [150, 120])
    np.testing.assert_allclose(det._windows[1], frame[352:, 480:, ::-1].transpose(2, 0, 1) / 255.0, atol=1e-6)
    with pytest.raises(ModelError, match="fixed input"):
        Detector(fixed_output_model(Path(fixed).parent / "fx.onnx", ANCHORS, POSE_META,
                                    input_dims=(1, 3, 256, 320)), window_hw=(128, 160))


# -- the real model ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_model() -> Path:
    path = Path(os.environ.get("EASYVIS_TEST_MODEL", SHIPPED))
    if not path.is_file():
        pytest.skip(f"no exported pose model at {path} (the lead ships models/easyvis-pose.onnx; "
                    f"set EASYVIS_TEST_MODEL to test another export)")
    return path


@pytest.fixture(scope="module")
def real(real_model) -> Detector:
    return Detector(real_model, threads=2)


@functools.lru_cache(maxsize=1)
def _dataset() -> Path:
    """The training run's dataset when it is here; else a small one rendered now (a clean clone)."""
    if (DATASET / "images" / "S1").is_dir():
        return DATASET
    import tempfile

    from appliance.lab.dataset import synth

    out = Path(tempfile.mkdtemp(prefix="easyvis-ds-"))
    synth(out, images=1, seed=7, val_images=20, progress=None)
    return out


def _dataset_frames(variant: str, n: int):
    files = sorted((_dataset() / "images" / variant).glob("*.jpg"))[:n]
    assert len(files) >= n, f"dataset variant {variant} at {_dataset()} has {len(files)} images"
    return files, [cv2.imread(str(f)) for f in files]


def test_real_model_metadata(real):
    assert real.info.kpt_shape == (4, 3) and real.names == {0: "grasper", 1: "bean"}
    assert real.input_hw == (256, 320)
    assert "CPUExecutionProvider" in real.session.get_providers()


def test_real_model_finds_the_labelled_graspers(real):
    from appliance.lab.evaluate import box_iou, read_labels

    files, frames = _dataset_frames("S1", 20)
    found = total = 0
    for i in range(0, 20, 5):
        for f, im, dets in zip(files[i:i + 5], frames[i:i + 5], real.detect(frames[i:i + 5])):
            gt = read_labels(_dataset() / "labels" / "S1" / (f.stem + ".txt"), im.shape[:2])
            gboxes = gt.box[gt.cls == 0]
            pboxes = np.array([d.box for d in dets if d.cls == 0]).reshape(-1, 4)
            total += len(gboxes)
            found += int((box_iou(gboxes, pboxes) > 0.3).any(1).sum()) if len(pboxes) else 0
            for d in dets:
                assert isinstance(d, Detection) and 0 <= d.box[0] <= d.box[2] <= 640
                assert 0 <= d.box[1] <= d.box[3] <= 480 and d.score > real.conf_threshold
    # A sanity check of letterbox and decode (a wrong mapping finds none; the shipped model finds
    # a fifth to a half of these at IoU 0.3); model quality is eval's job.
    assert total and found >= 0.2 * total, f"found {found} of {total} labelled graspers"


def test_real_model_black_frame_is_empty(real):
    assert real.detect([np.zeros((480, 640, 3), np.uint8)] * 5) == [[]] * 5
    assert real.detect([np.full((480, 640, 3), 255, np.uint8)]) == [[]]


def test_real_model_batch_equals_single_views(real):
    _, frames = _dataset_frames("S4", 3)
    batched = real.detect([frames[0], None, frames[1], frames[2]])
    single = [real.detect([f])[0] for f in frames]
    assert batched[1] == []
    for a, b in zip([batched[0], batched[2], batched[3]], single):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert x.cls == y.cls
            np.testing.assert_allclose(x.box, y.box, atol=0.05)
            np.testing.assert_allclose(x.keypoints, y.keypoints, atol=0.05)


def test_real_model_bad_frames_never_raise(real):
    _, frames = _dataset_frames("S1", 1)
    out = real.detect([np.zeros((480, 640, 3), np.float64), np.zeros((480, 640), np.uint8), None, frames[0],
                       frames[0][:, :, :2], frames[0][::2, ::2]])
    assert out[:3] == [[], [], []] and out[4] == [] and isinstance(out[3], list) and isinstance(out[5], list)


def test_bench_detector_times_every_mode(fixed):
    from appliance.lab.bench_detector import bench, report

    r = bench(fixed, _dataset(), sets=4, warmup=1, stock=False, block=2, window_hw=(128, 160), full_every=4,
              refine=True)
    for name in ("ours", "ours_refine", "windows"):
        assert r[name]["n"] == 4 and r[name]["median_ms"] > 0
    assert r["window"] == [128, 160]
    assert r["guided_mean_ms"] == pytest.approx((r["ours_refine"]["median_ms"] + 3 * r["windows"]["median_ms"]) / 4)
    text = report(r)
    assert "128x160 native-resolution windows" in text and "with refine every 4 frame sets" in text


def test_from_config_sizes(fixed, tmp_path):
    from appliance.config import Detector as DetectorConfig
    from appliance.config import parse_config
    from appliance.errors import ConfigError

    cfg = DetectorConfig(model="fixed.onnx", input=[192, 256], window=[160, 224], refine=True)
    det = Detector.from_config(cfg, lambda p: fixed.parent / p)
    assert det.input_hw == (192, 256) and det.window_hw == (160, 224) and det.refine
    with pytest.raises(ConfigError, match=r"detector.window: .*multiples of 32"):
        parse_config({"detector": {"window": [150, 224]}})


def test_real_model_in_chunks_equals_one_batch(real, real_model):
    """max_batch splits a frame set's views (and windows) into several calls: same detections,
    also on the next frame set (the chunks' bound buffers are reused, not stale)."""
    from appliance.config import parse_config
    from appliance.sim.clip import render_clip

    clip = render_clip(parse_config({"source": {"fake": {"clip_frames": 2}}}))
    chunked = Detector(real_model, threads=2, max_batch=2)
    for jpegs in clip.jpegs:
        frames = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in jpegs]
        one, parts = real.detect(frames), chunked.detect(frames)
        assert sum(map(len, one)) > 0
        wins = [(v, 320.0, 240.0) for v in range(len(frames))]
        for a_view, b_view in zip(one + [w[2] for w in real.detect_windows(frames, wins)],
                                  parts + [w[2] for w in chunked.detect_windows(frames, wins)]):
            assert [d.cls for d in a_view] == [d.cls for d in b_view]
            for x, y in zip(a_view, b_view):
                np.testing.assert_allclose(x.keypoints, y.keypoints, atol=0.05)


def test_narrow_calls_run_on_a_one_thread_session_with_the_same_detections(real, real_model):
    """narrow_calls: a call of at most that many images runs on the one-thread session, a wider
    one on the configured session, with the same detections as
    one session for all; the bound buffers belong to the session that made them."""
    _, frames = _dataset_frames("S4", 3)
    det = Detector(real_model, threads=2, narrow_calls=2)
    assert det.narrow_calls == 2 and det._narrow is not None
    for ims, session in (([frames[0]], det._narrow), (frames[:2], det._narrow), (frames, det.session)):
        for _ in range(2):                 # the first call binds the buffers, the second runs them
            for a_view, b_view in zip(real.detect(ims), det.detect(ims)):
                assert len(a_view) == len(b_view)
                for x, y in zip(a_view, b_view):
                    np.testing.assert_allclose(x.keypoints, y.keypoints, atol=0.05)
        assert det._bound[("frames", len(ims))][0] is session
    assert sum(map(len, det.detect(frames))) > 0
    assert Detector(real_model, threads=1, narrow_calls=2)._narrow is None   # nothing to narrow


def test_bench_detector_clip_runs_the_configs_guided_stage():
    """bench detector --clip: the shipped config's tracker-guided stage over the fake clip, frame
    set after frame set (the stock predictor left out here)."""
    from appliance.lab.bench_detector import bench_guided, report_guided
    from appliance.config import load_config

    if not SHIPPED.is_file():
        pytest.skip(f"no shipped model at {SHIPPED}")
    g = bench_guided(load_config(None), sets=6, block=3, stock=False)
    assert g["stage"] == "GuidedStage" and g["views"] == 5 and g["sets"] == 6
    assert g["guided"]["n"] == 6 and g["guided"]["mean_ms"] > 0
    # what the latency sees leaves out the whole frames deferred to after the pose, no more
    assert g["guided_before_pose"]["n"] == 6
    assert 0 < g["guided_before_pose"]["mean_ms"] <= g["guided"]["mean_ms"]
    assert g["passes"]["full"] >= 1 and sum(g["passes"].values()) >= 6
    assert "on the fake array's clip (6 frame sets of 5 views" in report_guided(g)


def test_eval_detector_command_scores_the_dataset_at_the_input_asked(tmp_path, capsys):
    from appliance.cli import main
    from appliance.lab.evaluate import read_labels

    ds, out = _dataset(), tmp_path / "not-yet" / "e.json"
    assert main(["eval", "detector", "--data", str(ds), "--variants", "S1", "--limit", "10",
                 "--input", "192", "256", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["input_hw"] == [192, 256] and r["head_model"].endswith("easyvis-head.onnx")
    v = r["variants"]["S1"]
    files = sorted((ds / "images" / "S1").glob("*.jpg"))[:10]
    labels = [read_labels(ds / "labels" / "S1" / (f.stem + ".txt"), (480, 640)) for f in files]
    assert v["images"] == 10
    assert v["box"]["per_class"]["0"]["n_gt"] == sum(int((g.cls == 0).sum()) for g in labels)
    assert v["box"]["per_class"]["1"]["n_gt"] == sum(int((g.cls == 1).sum()) for g in labels)
    assert 0 < v["box"]["map50"] <= 1
    assert f"wrote {out}" in capsys.readouterr().out
