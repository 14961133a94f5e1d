"""The grasper head model (appliance/head.py): crop geometry, bad files, and the shipped
model against the simulator's truth."""
from pathlib import Path

import numpy as np
import pytest

from appliance.errors import ModelError
from appliance.detect.head import (CROP, NATIVE, SCALED, SHAFT_PER_JAW, CropGeometry, HeadModel, crop_transform, cut,
                            head_axis, jaw_reach, to_crop, to_image)

REPO = Path(__file__).resolve().parents[1]
HEAD = REPO / "models" / "easyvis-head.onnx"
POSE = REPO / "models" / "easyvis-pose.onnx"


def test_crop_turns_the_shaft_down_and_keeps_left_left():
    wrist, axis = np.array([300.0, 200.0]), np.array([0.6, -0.8])   # the jaws point up-right
    M = crop_transform(wrist, axis)
    assert np.linalg.det(M[:, :2]) == pytest.approx(1.0)             # a rotation, no mirror
    assert to_crop(M, wrist) == pytest.approx([CROP / 2, CROP / 2 - 24.0])
    ahead = to_crop(M, wrist + 10 * axis) - to_crop(M, wrist)
    assert ahead == pytest.approx([0.0, 10.0])                       # along the shaft = down
    # dataset.order_jaws: jaw A has the larger cross(axis, tip - wrist); it must land left
    left = wrist + 10 * axis + 5 * np.array([axis[1], -axis[0]]) * -1
    cross = axis[0] * (left - wrist)[1] - axis[1] * (left - wrist)[0]
    assert cross > 0 and to_crop(M, left)[0] < CROP / 2
    p = np.array([[10.0, 20.0], [500.0, 400.0]])
    assert to_image(M, to_crop(M, p)) == pytest.approx(p)


def test_scaled_crop_puts_the_wrist_ahead_px_above_the_centre_in_crop_px():
    wrist, axis = np.array([300.0, 200.0]), np.array([0.0, -1.0])
    M = crop_transform(wrist, axis, scale=0.5, ahead=14.0)
    assert np.linalg.det(M[:, :2]) == pytest.approx(0.25)
    assert to_crop(M, wrist) == pytest.approx([CROP / 2, CROP / 2 - 14.0])
    assert to_crop(M, wrist + 40 * axis) - to_crop(M, wrist) == pytest.approx([0.0, 20.0])


def test_the_crop_scale_brings_the_jaw_reach_to_the_geometry_s_size():
    kp = np.array([[95.0, 140], [105, 140], [100, 100], [100, 0]])   # jaws 40 px from the wrist
    ones = np.ones(4)
    assert jaw_reach(kp, ones, 0.3) == pytest.approx(40.0)
    # no jaws: the shaft point's distance, then the box side, by their measured ratios
    assert jaw_reach(kp, np.array([0.1, 1, 1, 1]), 0.3) == pytest.approx(100.0 / SHAFT_PER_JAW)
    box = np.array([80.0, 90, 120, 150])
    assert jaw_reach(kp, np.array([0.1, 1, 1, 0.1]), 0.3, box) == pytest.approx(np.sqrt(40 * 60) / 3.1)
    assert jaw_reach(kp, np.array([0.1, 1, 1, 0.1]), 0.3) is None
    g = CropGeometry(ahead_px=14.0, jaw_px=28.0, scale_range=(0.25, 2.0))
    assert g.scale(kp, ones, 0.3) == pytest.approx(0.7)
    far = kp.copy()
    far[:2, 1] = 101.0                       # jaws 1 px from the wrist: clipped, not 28x
    assert g.scale(far, ones, 0.3) == pytest.approx(2.0)
    assert g.scale(kp, np.zeros(4), 0.3) == 1.0      # nothing known: native resolution
    assert NATIVE.scale(kp, ones, 0.3) == 1.0


def test_cut_samples_the_image_where_the_transform_says():
    im = np.zeros((480, 640, 3), np.uint8)
    im[190:211, 290:311] = 255                                   # a white square at (300, 200)
    M = crop_transform(np.array([300.0, 176.0]), np.array([0.0, 1.0]))   # 24 px above it
    c = cut(im, M)
    assert c.shape == (CROP, CROP, 3)
    ys, xs = np.nonzero(c[..., 0] > 128)
    assert abs(xs.mean() - CROP / 2 + 0.5) < 1.0 and abs(ys.mean() - CROP / 2 + 0.5) < 1.0


def test_head_axis_from_the_shaft_point_or_the_jaws():
    kp = np.array([[100.0, 50], [110, 50], [105, 30], [105, 0]])
    assert head_axis(kp, np.ones(4), 0.3) == pytest.approx([0, 1])
    assert head_axis(kp, np.array([1, 1, 1, 0.1]), 0.3) == pytest.approx([0, 1])
    assert head_axis(kp, np.array([1, 1, 0.1, 1]), 0.3) is None
    assert head_axis(kp, np.array([0.1, 1, 1, 0.1]), 0.3) is None
    # a shaft point on the jaws' side of the wrist is not believed: the jaws give the direction
    wrong = kp.copy()
    wrong[3] = [130.0, 45.0]
    assert head_axis(wrong, np.ones(4), 0.3) == pytest.approx([0, 1])
    assert head_axis(wrong, np.array([0.1, 1, 1, 1]), 0.3) == pytest.approx(np.array([-25.0, -15.0]) / np.hypot(25, 15))


def test_bad_head_model_files_say_what_is_wrong(tmp_path):
    with pytest.raises(ModelError, match="no such head model file.*train-head"):
        HeadModel(tmp_path / "missing.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(ModelError, match="bad.onnx: not a readable ONNX model"):
        HeadModel(bad)
    with pytest.raises(ModelError, match=r"a head model takes \(N, 3, 96, 96\)"):
        HeadModel(POSE)          # the pose model is a valid ONNX file of the wrong kind


@pytest.mark.skipif(not HEAD.is_file(), reason="models/easyvis-head.onnx not built")
def test_the_shipped_head_model_says_its_crop_geometry():
    assert HeadModel(HEAD).geometry == SCALED and SCALED.jaw_px is not None
    # a model with no geometry in its metadata is the first head model: native-resolution crops
    from appliance.detect.head import read_geometry
    from appliance.detect.onnx_model import make_session

    assert read_geometry(make_session(POSE, ["CPUExecutionProvider"], 1, spin=False), POSE) == NATIVE


@pytest.mark.skipif(not HEAD.is_file(), reason="models/easyvis-head.onnx not built")
def test_head_model_brings_keypoints_nearer_the_truth(sim5):
    """Full passes of the pose model on rendered views, with and without the head model: the
    wrist and jaw tips of matched graspers against the simulator's truth (px)."""
    from appliance.detect.model import Detector
    from appliance.sim.motion import BeanDrop

    plain = Detector(POSE, input_hw=(224, 288))
    headed = Detector(POSE, input_hw=(224, 288), head_model=HEAD)
    clip = BeanDrop(seed=3)
    err = {"plain": [], "head": []}
    for t in np.linspace(1.0, 6.0, 6):
        fs = sim5.render(clip.scene(t))
        for name, det in (("plain", plain), ("head", headed)):
            out = det.detect(fs.images)
            for v, dets in enumerate(out):
                if fs.truth.visibility[v, 0, 2] != 2:
                    continue
                gt = fs.truth.keypoints_2d[v, 0]
                tools = [d for d in dets if d.cls == 0]
                if not tools:
                    continue
                d = min(tools, key=lambda d: np.linalg.norm(d.keypoints[2] - gt[2]))
                if np.linalg.norm(d.keypoints[2] - gt[2]) > 30:
                    continue
                k = d.keypoints
                jaw = min(np.linalg.norm(k[:2] - gt[:2], axis=1).mean(), np.linalg.norm(k[[1, 0]] - gt[:2], axis=1).mean())
                err[name].append((np.linalg.norm(k[2] - gt[2]), jaw))
    assert headed.head_refined >= len(err["head"]) >= 10
    plain_e, head_e = np.median(err["plain"], axis=0), np.median(err["head"], axis=0)
    assert head_e[0] < 0.7 * plain_e[0]      # wrist
    assert head_e[1] < 0.6 * plain_e[1]      # jaw tips


@pytest.mark.skipif(not HEAD.is_file(), reason="models/easyvis-head.onnx not built")
def test_add_peaks_keeps_the_keypoints_and_a_model_without_peaks_still_runs(tmp_path):
    """The shipped head model has its heatmaps' peaks as a second output (add_peaks, from the
    same weights); a head model without them (the first ones) runs as before, with NaN peaks."""
    onnx = pytest.importorskip("onnx", reason="the training extra (onnx) edits ONNX graphs")
    from appliance.detect.model import Detection
    from appliance.detect.head import PEAKS, add_peaks

    shipped = HeadModel(HEAD)
    assert shipped.has_peaks and shipped.outputs == ["keypoints", PEAKS]
    m = onnx.load(str(HEAD))
    m.graph.node.remove(next(n for n in m.graph.node if PEAKS in n.output))
    m.graph.output.remove(next(o for o in m.graph.output if o.name == PEAKS))
    old_path = tmp_path / "old-head.onnx"
    onnx.save(m, str(old_path))
    old = HeadModel(old_path)
    crops = np.random.default_rng(0).integers(0, 256, (3, CROP, CROP, 3), np.uint8)
    q_old, p_old = old.predict(crops)
    q, p = shipped.predict(crops)
    assert not old.has_peaks and np.isnan(p_old).all() and np.isfinite(p).all()
    np.testing.assert_array_equal(q_old, q)
    image = np.full((480, 640, 3), 90, np.uint8)
    dets = [[Detection(0, 0.9, np.array([280.0, 180.0, 360.0, 260.0]),
                       np.array([[310.0, 250.0], [330.0, 250.0], [320.0, 220.0], [320.0, 160.0]]), np.ones(4))]]
    assert old.refine([image], dets) == 1 and np.isnan(dets[0][0].head_peak)
    add_peaks(old_path)
    add_peaks(old_path)                                   # a second time changes nothing
    again = HeadModel(old_path)
    assert again.outputs == ["keypoints", PEAKS]
    q2, p2 = again.predict(crops)
    np.testing.assert_array_equal(q2, q)
    np.testing.assert_allclose(p2, p, rtol=1e-6)
    assert shipped.refine([image], dets) == 1 and 0 < dets[0][0].head_peak < 1
