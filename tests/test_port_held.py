"""A tracked tool keeps its trocar port against a shaft that two views measured, one of them
wrong (issue 20: the published jaws 17.3 mm and the shaft 39.4 deg off the truth in one bench
run of four). Two views' planes always meet, so eq. 1-2 from two views cannot be checked: one
pose-model window's stray shaft point put the shaft through the other port, the tracker's prior
then held that port (the head model's followed detections carry no shaft point to correct it),
and the jaw fit and the head model's crops followed the wrong shaft for seconds."""
import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.reconstruct.reconstructor import Reconstructor
from appliance.sim.motion import PORTS, BeanDrop
from appliance.sim.oracle import OracleDetector
from appliance.skeleton import GRASPER, SHAFT, WRIST


@pytest.fixture(scope="module")
def scenes(sim5):
    """BeanDrop (right port) frame sets with the tool's wrist and shaft point in four views or more."""
    clip = BeanDrop(seed=5)
    out = [sim5.render(clip.scene(t)) for t in np.linspace(1.2, 4.0, 6)]
    return [fs for fs in out if ((fs.truth.visibility[:, 0, 2:] == 2).all(axis=1)).sum() >= 4]


def _on_port_line(rig, v, wrist, port, at_px):
    """The image point of view v on the shaft line from ``port`` to ``wrist``, ``at_px`` from the wrist."""
    d = (wrist - port) / np.linalg.norm(wrist - port)
    a, b = rig[v].project(np.stack([wrist, wrist - 30.0 * d]))
    return a + at_px * (b - a) / np.linalg.norm(b - a)


def _shafts_only_in(dets, shafts: dict[int, np.ndarray]):
    """The grasper detections with a shaft point only in the views of ``shafts`` (view -> px)."""
    out = []
    for v, ds in enumerate(dets):
        row = []
        for d in ds:
            if d.cls == GRASPER:
                kp, conf = d.keypoints.copy(), d.kpt_conf.copy()
                if v in shafts:
                    kp[SHAFT] = shafts[v]
                else:
                    conf[SHAFT] = 0.0
                d = dataclasses.replace(d, keypoints=kp, kpt_conf=conf)
            row.append(d)
        out.append(row)
    return out


def test_two_views_shaft_with_one_stray_point_does_not_move_a_tracked_tool_to_the_other_port(sim5, scenes):
    """One view's shaft point right, another's on the left port's line: eq. 1-2 alone puts the shaft
    through the left port; the tool tracked through the right one keeps it (one view for each), as
    it does when the stray point is the only shaft point (one view for the left port, none for it).
    Shaft points of three views on the left port's line move it there: a track that came through the
    wrong port is corrected by views that agree."""
    rig = sim5.rig
    rec = Reconstructor(rig, ports=list(PORTS.values()), jaw_length_mm=16.0)
    right, left = np.array(PORTS["right"]), np.array(PORTS["left"])
    stray = 0
    for i, fs in enumerate(scenes):
        dets = OracleDetector(noise_px=0.5, seed=50 + i).detect_truth(fs.truth)
        X = fs.truth.keypoints_3d[0]
        seen = [v for v in range(len(rig)) if (fs.truth.visibility[v, 0, 2:] == 2).all()]
        toward = (X[WRIST] - right) / np.linalg.norm(X[WRIST] - right)
        tracked = {"shaft": np.concatenate([X[WRIST] + 1.0, toward])[None]}      # tracked through the right port
        for good, bad in ((a, b) for a in seen for b in seen if a != b):
            at = np.linalg.norm(fs.truth.keypoints_2d[bad, 0, SHAFT] - fs.truth.keypoints_2d[bad, 0, WRIST])
            two = _shafts_only_in(dets, {good: fs.truth.keypoints_2d[good, 0, SHAFT],
                                         bad: _on_port_line(rig, bad, X[WRIST], left, at)})
            if not np.array_equal(rec(two).tools[0].port_mm, left):
                continue                          # this pair's planes did not meet near the left port
            stray += 1
            t = rec(two, tracked).tools[0]
            assert np.array_equal(t.port_mm, right), (i, good, bad)
            truth_dir = -fs.truth.shaft_axis[0]
            assert np.degrees(np.arccos(np.clip(t.shaft_dir @ truth_dir, -1, 1))) < 2.0
            # the stray point alone, the one view with a shaft point (a pose-model window among
            # followed views): it fits the left port's line only, and one view does not move a track
            one = _shafts_only_in(dets, {bad: _on_port_line(rig, bad, X[WRIST], left, at)})
            assert np.array_equal(rec(one, tracked).tools[0].port_mm, right), (i, bad)
        three = {v: _on_port_line(rig, v, X[WRIST], left, 40.0) for v in seen[:3]}
        assert np.array_equal(rec(_shafts_only_in(dets, three), tracked).tools[0].port_mm, left)
    assert stray >= 3, stray          # the case of issue 20 was made (eq. 1-2 alone took the left port)


def test_an_untracked_tool_takes_the_port_that_two_views_shaft_points_fit(sim5, scenes):
    """A tool no track holds yet, three views with a shaft point, one of them 60 px off the shaft:
    eq. 1-2 through all three turns tens of degrees (before, it was snapped to the other port or,
    beyond port_max_deg of both, published as it was, and the track then held it); the two views
    that fit the right port's line give that port."""
    rig = sim5.rig
    plain = Reconstructor(rig)
    ported = Reconstructor(rig, ports=list(PORTS.values()), jaw_length_mm=16.0)
    turned = 0
    for i, fs in enumerate(scenes):
        dets = OracleDetector(noise_px=0.5, seed=70 + i).detect_truth(fs.truth)
        seen = [v for v in range(len(rig)) if (fs.truth.visibility[v, 0, 2:] == 2).all()]
        truth_dir = -fs.truth.shaft_axis[0]
        for bad in seen[:3]:
            kp = fs.truth.keypoints_2d[:, 0]
            along = (kp[bad, SHAFT] - kp[bad, WRIST]) / np.linalg.norm(kp[bad, SHAFT] - kp[bad, WRIST])
            shafts = {v: kp[v, SHAFT] for v in seen[:3]}
            shafts[bad] = kp[bad, SHAFT] + 60.0 * np.array([-along[1], along[0]])
            three = _shafts_only_in(dets, shafts)
            eq12 = np.degrees(np.arccos(min(1.0, abs(plain(three).tools[0].shaft_dir @ truth_dir))))
            turned += eq12 > 10.0
            t = ported(three).tools[0]
            assert np.array_equal(t.port_mm, np.array(PORTS["right"])), (i, bad, eq12)
            assert np.degrees(np.arccos(np.clip(t.shaft_dir @ truth_dir, -1, 1))) < 2.0
    assert turned >= 3, turned          # eq. 1-2 was led astray in these cases


@pytest.fixture(scope="module")
def shipped():
    """The shipped config, its clip (decoded) and rig, for the replays below."""
    import cv2

    from appliance.config import load_config
    from appliance.pipeline.build import build_rig
    from appliance.sim.clip import render_clip

    from test_detect import SHIPPED
    from test_head import HEAD

    if not (SHIPPED.is_file() and HEAD.is_file()):
        pytest.skip(f"no shipped models at {SHIPPED.parent}")
    cfg = load_config("config/box-5cam.toml")
    clip = render_clip(cfg)
    images = [[cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in s] for s in clip.jpegs]
    return cfg, clip, images, build_rig(cfg)


@pytest.mark.parametrize("start", [32, 74])
def test_the_shipped_pipeline_replayed_keeps_the_tool_on_its_port(shipped, start):
    """The shipped config's stages (guided detection with the head model, the reconstruction with
    its ports and jaw model, the tracker) over the fake array's clip as it replays it (bouncing),
    36 frame sets from frame set ``start``. Before the fix, from 32: at the 21st frame set the
    pose model's windows in views 1 and 2 gave the only shaft points, one of them stray, and every
    later pose went through the left port (jaws 8-26 mm, shaft 57-73 deg off the truth, 25 frame
    sets, until the tool was lost); on the schedule before confirm_sets the same came from 138
    (68 frame sets). From 74: a whole pass's stray shaft points turned eq. 1-2 tens of degrees,
    and the new tool was born through the left port, or (on the schedule before confirm_sets)
    beyond port_max_deg of both, its track then holding that direction (no port, jaws 13-22 mm,
    shaft 38-50 deg off, 36 frame sets). The replay's schedule decides which frame set goes
    wrong: a change to the detect stage may move these cases; the tests above hold the mechanism."""
    from drivers.fake import clip_frame

    from appliance.lab.eval_reconstruction import pose_errors, score_poses
    from appliance.pipeline.build import build_detector
    from appliance.reconstruct.track import Tracker

    cfg, clip, images, rig = shipped
    stage = build_detector(cfg, clip, rig)
    rec, tracker = Reconstructor.from_config(rig, cfg), Tracker.from_config(cfg)
    right = np.array(PORTS["right"])
    err = pose_errors()
    ports = []
    for seq in range(start, start + 36):
        f = clip_frame(seq, len(clip.jpegs), bounce=True)
        fs = SimpleNamespace(images=lambda f=f: images[f])
        stage.read(fs)
        r = tracker.update(rec(stage.detect_frameset(fs), tracker.priors()), seq / clip.fps)
        stage.observe(r)
        score_poses(r, clip.truths[f], err)
        ports += [t.port_mm for t in r.tools if not t.held]
    assert len(ports) >= 30
    assert all(np.array_equal(p, right) for p in ports), [p[0] for p in ports]
    assert np.median(err["jaw"]) < 3.0 and np.median(err["shaft_deg"]) < 1.0, err
    assert max(err["shaft_deg"]) < 3.0, max(err["shaft_deg"])


def test_a_tool_in_view_gets_every_views_whole_frame_until_it_is_tracked():
    """reconstruct.confirm_sets 3: a new tool is published after three frame sets in a row from
    three views, which the search's half of the views (5 views: 3 and 2 in turn) never gave: with
    the shipped config no tool was ever published. While the whole frames show a tool nothing
    tracks, every view's whole frame runs, at most 2 x confirm_sets in a row; then the search."""
    from appliance.detect.guided import GuidedStage
    from appliance.detect.model import Detector
    from appliance.sim.rigs import sim_rig

    import tempfile
    from pathlib import Path

    from test_detect import ANCHORS, POSE_META, fixed_output_model
    from test_guided import _frames, _rec

    rig = sim_rig(["left"])
    with tempfile.TemporaryDirectory() as tmp:
        # a grasper in every view, where two views' wrists triangulate to one point
        model = fixed_output_model(Path(tmp) / "fixed.onnx", ANCHORS[:, :, :5], POSE_META)

        def wholes(confirm_sets, tracked_at=None):
            st = GuidedStage(Detector(model, window_hw=(256, 320)), rig, full_every=4, staggered=True,
                             confirm_sets=confirm_sets)
            fs, out = _frames(), []
            for k in range(9 if tracked_at is None else tracked_at + 1):
                out.append(st._plan_for(fs)[0])
                st.detect_frameset(fs)
                st.observe(_rec([np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)]
                                if k == tracked_at else []))
            return out, st

        assert wholes(1)[0] == [True] + [False] * 8                 # as before: the search at once
        assert wholes(3)[0] == [True] * 7 + [False] * 2             # the first, then 2 x 3; spent
        out, st = wholes(3, tracked_at=2)
        assert out == [True] * 3 and st._coming == 0 and not st._searching()   # tracked: windows next
