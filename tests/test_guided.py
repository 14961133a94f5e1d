"""Tracker-guided detection: the schedule of full passes and windows, where windows go,
and what a window pass returns. A real Detector on a fixed-output ONNX model (its
prediction per window is known exactly) and the simulator's rig."""
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.detect import Detector
from appliance.guided import GuidedStage
from appliance.reconstruct import Reconstruction, ToolEstimate
from appliance.sim.rigs import sim_rig

from test_detect import ANCHORS, POSE_META, fixed_output_model


@pytest.fixture(scope="module")
def fixed(tmp_path_factory):
    return fixed_output_model(tmp_path_factory.mktemp("g") / "fixed.onnx", ANCHORS, POSE_META)


@pytest.fixture(scope="module")
def rig():
    return sim_rig()


def _frames(n=5):
    return SimpleNamespace(images=lambda: [np.random.default_rng(i).integers(0, 256, (480, 640, 3), np.uint8)
                                           for i in range(n)])


def _rec(points_mm):
    tools = []
    for X in points_mm:
        X = np.asarray(X, float)
        tools.append(ToolEstimate(X, np.ones((4, 5), bool), np.zeros(4), np.array([0, 0, 1.0]), 30.0,
                                  np.zeros((5, 4, 2))))
    return Reconstruction(tuple(tools), (), 0.0, 0)


def test_full_pass_then_windows_then_full_again(fixed, rig):
    det = Detector(fixed, window_hw=(256, 320))
    st = GuidedStage(det, rig, full_every=3)
    fs = _frames()
    full = st.detect_frameset(fs)
    assert (st.full_passes, st.window_passes) == (1, 0)
    # no tool tracked yet: the next one is full again
    st.observe(_rec([]))
    st.detect_frameset(fs)
    assert st.full_passes == 2
    # a tool in the middle of the box: windows where it projects
    tool = np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)
    st.observe(_rec([tool]))
    uv = rig.project(tool)
    want = (uv.min(axis=1) + uv.max(axis=1)) / 2
    np.testing.assert_allclose(st._heads[0], want)
    out = st.detect_frameset(fs)
    assert (st.full_passes, st.window_passes) == (2, 1)
    for v, dets in enumerate(out):
        tools = [d for d in dets if d.cls == 0]
        # the fixed model's grasper in its window: head centre (160, 120), 8 px from the window's
        # centre, so within the gate; in frame pixels it sits at the window's corner + (150, 120)
        assert len(tools) == 1
        x0 = int(np.clip(round(want[v, 0] - 160), 0, 320))
        y0 = int(np.clip(round(want[v, 1] - 128), 0, 224))
        np.testing.assert_allclose(tools[0].keypoints[0], [x0 + 150, y0 + 120])
        # beans: the window's own inside it, the full pass's elsewhere
        assert all(d.cls == 1 for d in dets if d not in tools)
        assert len([d for d in dets if d.cls == 1]) >= 1
    st.observe(_rec([tool]))
    st.detect_frameset(fs)
    assert (st.full_passes, st.window_passes) == (2, 2)
    st.observe(_rec([tool]))
    st.detect_frameset(fs)                 # every 3rd frame set: full
    assert (st.full_passes, st.window_passes) == (3, 2)
    assert [sum(d.cls == 0 for d in v) for v in full] == [2] * 5


def test_losing_a_tool_or_its_views_forces_a_full_pass(fixed, rig):
    det = Detector(fixed, window_hw=(256, 320))
    st = GuidedStage(det, rig, full_every=10)
    fs = _frames()
    tool = np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)
    st.detect_frameset(fs)
    st.observe(_rec([tool, tool + 30]))
    st.detect_frameset(fs)
    assert st.window_passes == 1
    st.observe(_rec([tool]))               # one of two tools gone
    st.detect_frameset(fs)
    assert (st.full_passes, st.window_passes) == (2, 1)
    # a tool whose windows find nothing near (far outside every view): full next time
    st.observe(_rec([tool + [0, 0, 5000]]))
    st.detect_frameset(fs)
    st.detect_frameset(fs)
    assert st.full_passes >= 3


def test_missing_view_gets_nothing(fixed, rig):
    det = Detector(fixed, window_hw=(256, 320))
    st = GuidedStage(det, rig, full_every=5)
    images = _frames().images()
    fs = SimpleNamespace(images=lambda: images)
    st.detect_frameset(fs)
    st.observe(_rec([np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)]))
    images[2] = None
    out = st.detect_frameset(fs)
    assert st.window_passes == 1 and out[2] == [] and all(out[v] for v in (0, 1, 3, 4))
