"""Mining: each flag where the paper's operator would put it, pre-labels from the other views, and
the pre-labels a labelling tool's file that import reads back."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.config import load_config
from appliance.lab.mine import MineSettings, Miner
from appliance.lab.prelabel import prelabels, write
from appliance.sim.motion import motion
from appliance.sim.oracle import OracleDetection, OracleDetector
from appliance.skeleton import BEAN, GRASPER, JAW_A, JAW_B, SHAFT, WRIST


@pytest.fixture(scope="module")
def frames(sim5):
    """Three rendered frame sets of the bean drop (the tool in every view) and their truth."""
    task = motion(1, 0, False)
    return [sim5.render(task.scene(t)) for t in (2.0, 2.0 + 1 / 30, 2.0 + 2 / 30)]


def _miner(rig5) -> Miner:
    return Miner(load_config(None), MineSettings(keep=2), rig=rig5)


def _fs(i: int, views: int = 5):
    return SimpleNamespace(frames=[object()] * views, sequence=100 + i, capture_ns=int(1e9 + i * 1e9 / 30))


def _oracle(truth) -> list[list]:
    dets = OracleDetector(noise_px=0.0, seed=1).detect_truth(truth)
    return [[dataclasses.replace(d, box=np.asarray(d.box, float)) for d in v] for v in dets]


def _moved(det: OracleDetection, dxy) -> OracleDetection:
    kp = np.array(det.keypoints, float)
    kp[[JAW_A, JAW_B, WRIST]] += dxy
    return dataclasses.replace(det, keypoints=kp, box=np.asarray(det.box, float) + [*dxy, *dxy])


def _kinds(m, view=None):
    return sorted({f.kind for f in m.flags if view is None or f.view == view})


def test_exact_detections_raise_no_flag(rig5, frames):
    miner = _miner(rig5)
    m = miner.step(_fs(0), _oracle(frames[0].truth))
    assert m.flags == [] and m.score == 0


def test_a_view_off_the_others_3d_disagrees(rig5, frames):
    miner = _miner(rig5)
    dets = _oracle(frames[0].truth)
    dets[2] = [_moved(d, (25.0, -10.0)) if d.cls == GRASPER else d for d in dets[2]]
    m = miner.step(_fs(0), dets)
    assert {(f.kind, f.view) for f in m.flags if f.kind == "disagree"} == {("disagree", 2)}


def test_a_view_without_the_tool_the_others_see_is_missing_it(rig5, frames):
    miner = _miner(rig5)
    dets = _oracle(frames[0].truth)
    dets[3] = [d for d in dets[3] if d.cls != GRASPER]
    m = miner.step(_fs(0), dets)
    assert [(f.kind, f.view, f.cls) for f in m.flags] == [("missing", 3, GRASPER)]
    assert m.views() == [3]


def test_a_phantom_no_view_confirms_is_alone_and_a_weak_bean_where_one_is_is_low_score(rig5, frames):
    miner = _miner(rig5)
    truth = frames[0].truth
    dets = _oracle(truth)
    tool = next(d for d in dets[1] if d.cls == GRASPER)
    dets[1].append(_moved(tool, (-200.0, 150.0)))
    bean = next(b for b in range(truth.beans_2d.shape[1]) if (truth.bean_visibility[:, b] == 2).all())
    c = truth.beans_2d[0, bean]
    dets[0] = [d for d in dets[0] if not (d.cls == BEAN and np.allclose(d.keypoints[0], c))]
    dets[0].append(OracleDetection(BEAN, 0.2, np.array([*c - 6, *c + 6]), np.tile(c, (4, 1)), np.full(4, 0.9)))
    m = miner.step(_fs(0), dets)
    assert ("alone", 1, GRASPER) in {(f.kind, f.view, f.cls) for f in m.flags}
    assert ("low_score", 0, BEAN) in {(f.kind, f.view, f.cls) for f in m.flags}
    assert not [f for f in m.flags if f.kind == "missing" and f.view == 0]   # the weak one is there


def test_a_keypoint_that_spikes_in_one_view_jumps(rig5, frames):
    miner = _miner(rig5)
    for i, fs in enumerate(frames):
        dets = _oracle(fs.truth)
        if i == 1:
            dets[4] = [_moved(d, (9.0, 0.0)) if d.cls == GRASPER else d for d in dets[4]]
        miner.step(_fs(i), dets)
    jumps = [(m.index, f.view) for m in miner.sets for f in m.flags if f.kind == "jump"]
    assert jumps == [(1, 4)]


def test_pick_keeps_the_worst_spread_over_time(rig5):
    miner = _miner(rig5)
    from appliance.lab.mine import Flag, MinedSet

    for i, score in enumerate([0, 3, 2.9, 0, 0, 1, 0, 0.5]):
        m = MinedSet(i, i, i, [True] * 5)
        if score:
            m.flags.append(Flag("disagree", 0, GRASPER, score, ""))
        miner.sets.append(m)
    miner.s = dataclasses.replace(miner.s, keep=3, min_gap=2)
    assert [m.index for m in miner.pick()] == [1, 5, 7]


def test_prelabels_from_the_other_views_land_on_the_truth(rig5, frames):
    miner = _miner(rig5)
    truth = frames[0].truth
    dets = _oracle(truth)
    dets[2] = [_moved(d, (25.0, -10.0)) if d.cls == GRASPER else d for d in dets[2]]
    m = miner.step(_fs(0), dets)
    pls = prelabels(miner, m, 2)
    tool = next(p for p in pls if p.label.cls == GRASPER)
    assert tool.views == 4
    kp, true = tool.label.keypoints, truth.keypoints_2d[2, 0]
    jaws = min(np.linalg.norm(kp[[JAW_A, JAW_B], :2] - true[[JAW_A, JAW_B]], axis=1).max(),
               np.linalg.norm(kp[[JAW_B, JAW_A], :2] - true[[JAW_A, JAW_B]], axis=1).max())
    assert jaws < 1.0 and np.linalg.norm(kp[WRIST, :2] - true[WRIST]) < 0.5
    assert np.linalg.norm(kp[SHAFT, :2] - true[SHAFT]) < 1.5
    beans = [p for p in pls if p.label.cls == BEAN]
    seen = [b for b in range(truth.beans_2d.shape[1]) if truth.bean_visibility[2, b] == 2]
    assert len(beans) >= len(seen) - 1
    for p in beans:
        assert np.min(np.linalg.norm(truth.beans_2d[2] - p.label.keypoints[0, :2], axis=1)) < 1.0


def test_written_prelabels_read_back_as_coco_and_cvat(rig5, frames, tmp_path):
    from appliance.lab.coco_io import read_coco
    from appliance.lab.cvat_io import read_cvat

    miner = _miner(rig5)
    dets = _oracle(frames[0].truth)
    dets[3] = [d for d in dets[3] if d.cls != GRASPER]
    m = miner.step(_fs(0), dets)
    frame = SimpleNamespace(image=frames[0].views[3].image)
    r = write(tmp_path, tmp_path / "session", miner, [m], {(0, 3): frame})
    assert r["images"] == 1 and r["labels"] >= 1 and r["agreed_3"] >= 1
    coco, cvat = read_coco(tmp_path / "annotations.json"), read_cvat(tmp_path / "annotations.xml")
    assert [i.name for i in coco] == [i.name for i in cvat] == ["session_s000100_left3.jpg"]
    for a, b in zip(coco[0].labels, cvat[0].labels):
        assert a.cls == b.cls
        np.testing.assert_allclose(a.keypoints, b.keypoints, atol=1e-3)
