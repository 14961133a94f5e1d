"""Tracker-guided detection: the schedule of full passes and windows, where windows go,
and what a window pass returns. A real Detector on a fixed-output ONNX model (its
prediction per window is known exactly) and the simulator's rig."""
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.config import Detector as DetectorConfig
from appliance.detect.model import Detector
from appliance.detect.guided import GuidedStage
from appliance.reconstruct.reconstructor import Reconstruction, ToolEstimate
from appliance.sim.rigs import sim_rig

from test_detect import ANCHORS, POSE_META, fixed_output_model


@pytest.fixture(scope="module")
def fixed(tmp_path_factory):
    return fixed_output_model(tmp_path_factory.mktemp("g") / "fixed.onnx", ANCHORS, POSE_META)


@pytest.fixture(scope="module")
def fixed_one(tmp_path_factory):
    """The fixed model without its second grasper (the one at the frame's top edge)."""
    return fixed_output_model(tmp_path_factory.mktemp("g1") / "fixed1.onnx", ANCHORS[:, :, :5], POSE_META)


# The fixed model's grasper in a whole 640x480 frame: head centre (320, 224), jaw A at (300, 224).
# In a 256x320 window centred there it lands at the window's corner (160, 96) + (150, 120).
HEAD = np.array([320.0, 224.0])


def _track_at_head(st, rig):
    """One tracked tool whose head is where the fixed model's grasper is, in every view."""
    st.observe(_rec([np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)]))
    st._heads = [np.tile(HEAD, (len(rig), 1))]


@pytest.fixture(scope="module")
def rig():
    return sim_rig()


def _frames(n=5):
    return SimpleNamespace(images=lambda: [np.random.default_rng(i).integers(0, 256, (480, 640, 3), np.uint8)
                                           for i in range(n)])


def _rec(points_mm, shaft_dir=(0, 0, 1.0)):
    tools = []
    for X in points_mm:
        X = np.asarray(X, float)
        tools.append(ToolEstimate(X, np.ones((4, 5), bool), np.zeros(4), np.array(shaft_dir, float), 30.0,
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


def test_staggered_full_passes_rotate_over_the_views(fixed_one, rig):
    """full_every 3, staggered: frame set k runs the whole frame in the views v with
    (k + v) % 3 == 0 and a window elsewhere: the grasper lands where each puts it."""
    det = Detector(fixed_one, window_hw=(256, 320))
    st = GuidedStage(det, rig, full_every=3, staggered=True)
    fs = _frames()
    st.detect_frameset(fs)                 # k = 1: nothing tracked yet, all views whole
    assert (st.full_passes, st.window_passes) == (1, 0)
    for k in range(2, 8):
        _track_at_head(st, rig)
        out = st.detect_frameset(fs)
        whole = [v for v in range(5) if (k + v) % 3 == 0]
        for v, dets in enumerate(out):
            (tool,) = [d for d in dets if d.cls == 0]
            np.testing.assert_allclose(tool.keypoints[0], [300, 224] if v in whole else [310, 216])
    assert (st.full_passes, st.window_passes) == (1, 6)
    st.observe(_rec([]))                    # the tool is lost: every view whole again
    st.detect_frameset(fs)
    assert st.full_passes == 2


def test_staggered_a_new_grasper_in_two_views_brings_a_full_pass(fixed, fixed_one, rig):
    """Staggered whole frames in views 1 and 4 (k = 2) find a grasper that the tracked tool does
    not explain (the fixed model's second one, at the top edge): the next frame set looks
    everywhere, since one view cannot triangulate it. Without it, the schedule goes on."""
    for model, want in ((fixed, (2, 1)), (fixed_one, (1, 2))):
        st = GuidedStage(Detector(model, window_hw=(256, 320)), rig, full_every=3, staggered=True)
        fs = _frames()
        st.detect_frameset(fs)             # k = 1: full
        for _ in range(2):                 # k = 2: views 1 and 4 whole; k = 3: full or windows
            _track_at_head(st, rig)
            st.detect_frameset(fs)
        assert (st.full_passes, st.window_passes) == want


def _encoded_frameset(seq: int, n: int = 5):
    import cv2

    from drivers.source import EncodedFrame, FrameSet

    frames = tuple(EncodedFrame(f"cam{v}", cv2.imencode(".jpg", img)[1].tobytes(), 0, seq)
                   for v, img in enumerate(_frames(n).images()))
    return FrameSet(seq, 0, tuple(f.camera for f in frames), frames)


def test_max_windows_reads_some_views_in_turn_and_leaves_the_rest_encoded(fixed_one, rig):
    """max_windows 2, staggered every 3rd: per frame set the views with a full pass plus windows
    in the next 2 views in turn; the others are not decoded, have no grasper, keep their beans."""
    det = Detector(fixed_one, window_hw=(256, 320))
    st = GuidedStage(det, rig, full_every=3, staggered=True, max_windows=2)
    first = _encoded_frameset(0)
    st.detect_frameset(first)              # k = 1: a full pass reads every view
    assert all(f.decoded for f in first.frames)
    held = [sum(d.cls == 1 for d in dets) for dets in st._beans]
    counts = np.zeros(5, int)
    for k in range(2, 8):
        _track_at_head(st, rig)
        fs = _encoded_frameset(k)
        images = st.read(fs)                   # the pipeline's decode stage
        out = st.detect_frameset(fs)
        read = [f.decoded for f in fs.frames]
        assert read == [im is not None for im in images]
        whole = [v for v in range(5) if (k + v) % 3 == 0]
        win = sorted((v for v in range(5) if v not in whole), key=lambda v: (v - k) % 5)[:2]
        assert read == [v in whole or v in win for v in range(5)], k
        for v in range(5):
            tools = [d.keypoints[0].tolist() for d in out[v] if d.cls == 0]
            assert tools == ([[300, 224]] if v in whole else [[310, 216]] if v in win else [])
            if not read[v]:
                assert sum(d.cls == 1 for d in out[v]) == held[v]
        counts += read
    assert (counts >= 3).all() and counts.sum() == 10 + 12   # every view read; 6 frame sets
    assert st.views_skipped == 30 - 22


def test_max_windows_are_shared_by_the_tools_each_in_its_own_turn(fixed_one, rig):
    """Two tracked tools, 4 windows: 2 each, tool 0 from view k on, tool 1 from half the views
    further, so the two skip different views; a view neither uses is not read."""
    st = GuidedStage(Detector(fixed_one, window_hw=(256, 320)), rig, full_every=5, max_windows=4)
    fs = _frames()
    st.detect_frameset(fs)                 # k = 1: full
    _track_at_head(st, rig)
    st._heads = st._heads * 2              # the same head twice: two tools as far as the plan goes
    whole, full, jobs, _, read = st._plan_for(fs)       # k = 2
    assert not whole and full == []
    assert jobs == [(0, 2), (0, 3), (1, 0), (1, 4)]
    assert read == [True, False, True, True, True]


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


# -- the shipped model on the fake array's clip -------------------------------------------------------
def test_guided_matches_full_passes_on_the_simulated_clip():
    import cv2

    from appliance.config import load_config
    from appliance.pipeline.build import build_detector, build_rig
    from appliance.sim.clip import render_clip
    from appliance.reconstruct.reconstructor import Reconstructor
    from appliance.reconstruct.track import Tracker

    from test_detect import SHIPPED

    if not SHIPPED.is_file():
        pytest.skip(f"no shipped model at {SHIPPED}")
    cfg = load_config(None)
    clip = render_clip(cfg, frames=40)
    rig = build_rig(cfg)
    images = [[cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in s] for s in clip.jpegs]
    results = {}
    for full_every, pose_every in ((1, 1), (4, 1), (4, 0)):
        d = cfg.detector.model_copy(update={"full_every": full_every, "window": [160, 224],
                                            "pose_every": pose_every})
        stage = build_detector(cfg.model_copy(update={"detector": d}), clip, rig)
        rec, tracker = Reconstructor(rig), Tracker()
        wrist, tools = [], []
        for i, ims in enumerate(images):
            r = tracker.update(rec(stage.detect_frameset(SimpleNamespace(images=lambda ims=ims: ims)),
                                   tracker.priors()), i / clip.fps)
            stage.observe(r)
            tools.append(len(r.tools))
            gt = clip.truths[i].keypoints_3d
            for t in r.tools:
                wrist.append(min(np.linalg.norm(t.keypoints_mm[2] - g[2]) for g in gt))
        results[full_every, pose_every] = (np.nanmedian(wrist), np.mean(tools), stage)
    (full_err, full_tools, _), (g_err, g_tools, g) = results[1, 1], results[4, 1]
    f_err, f_tools, f = results[4, 0]
    print(f"followed by the head model ({f.followed} detections): wrist {f_err:.1f} mm, {f_tools:.2f} tools")
    assert f.followed >= len(images) and f.window_passes >= len(images) // 2
    assert f_tools <= max(1.2, full_tools + 0.1), (f_tools, full_tools)
    assert f_err <= 1.25 * full_err + 0.5, (f_err, full_err)
    print(f"full passes: wrist {full_err:.1f} mm, {full_tools:.2f} tools; guided ({g.full_passes} full, "
          f"{g.window_passes} windows): wrist {g_err:.1f} mm, {g_tools:.2f} tools")
    assert g.window_passes >= len(images) // 2, (g.full_passes, g.window_passes)
    # one grasper in the clip: windows must not breed phantom tools, nor lose accuracy
    assert g_tools <= max(1.2, full_tools + 0.1), (g_tools, full_tools)
    assert g_err <= 1.25 * full_err + 0.5, (g_err, full_err)


def test_staggered_new_graspers_that_disagree_in_3d_bring_no_full_pass(fixed):
    """Both arrays, staggered every 5th: at k = 2 the whole frames are views 3 (left array) and
    8 (right array), looking at the box from opposite sides. The fixed model's second grasper
    sits at the same pixel in both, which is no single point in 3D: a false detection, not a
    tool that came in, so the windows go on. At k = 3 views 2 and 7 add theirs, and 2 and 3,
    neighbours in one array, agree: the next frame set looks everywhere."""
    from appliance.sim.rigs import sim_rig

    rig10 = sim_rig(["left", "right"])
    st = GuidedStage(Detector(fixed, window_hw=(256, 320)), rig10, full_every=5, staggered=True)
    fs = _frames(10)
    st.detect_frameset(fs)                 # k = 1: full
    _track_at_head(st, rig10)
    st.detect_frameset(fs)                 # k = 2: views 3 and 8 whole
    assert sorted(st._unexplained) == [3, 8] and not st._force_full
    _track_at_head(st, rig10)
    st.detect_frameset(fs)                 # k = 3: windows; views 2 and 7 whole
    assert (st.full_passes, st.window_passes) == (1, 2)
    assert sorted(st._unexplained) == [2, 3, 7, 8] and st._force_full


@pytest.mark.parametrize("arrays", [["left", "right"], ["left"]])
def test_searching_reads_half_the_views_in_turn(fixed_one, arrays):
    """Nothing tracked after a full pass, 10 or 5 views: each frame set runs the whole frame of
    the views v with (k + v) even and leaves the others encoded; once a tool is tracked, windows."""
    from appliance.sim.rigs import sim_rig

    rig = sim_rig(arrays)
    V = len(rig)
    st = GuidedStage(Detector(fixed_one, window_hw=(256, 320)), rig, full_every=4, staggered=True)
    st.detect_frameset(_encoded_frameset(0, V))           # k = 1: full
    for k in (2, 3):
        st.observe(_rec([]))                              # nothing found
        fs = _encoded_frameset(k, V)
        out = st.detect_frameset(fs)
        assert [f.decoded for f in fs.frames] == [(k + v) % 2 == 0 for v in range(V)]
        assert [sum(d.cls == 0 for d in o) for o in out] == [int((k + v) % 2 == 0) for v in range(V)]
    assert (st.full_passes, st.search_passes, st.window_passes) == (1, 2, 0)
    _track_at_head(st, rig)
    st.detect_frameset(_encoded_frameset(4, V))
    assert (st.full_passes, st.search_passes, st.window_passes) == (1, 2, 1)


def test_pose_every_follows_with_the_head_model_only_where_the_pose_model_found_the_tool(fixed_one, rig):
    """pose_every 0, staggered every 4th: between full passes the head model alone follows a
    tracked tool in the views where the pose model found it lately; a view where it has not
    (or a held tool) gets the pose model's window instead. Followed detections carry no shaft
    point (the tracker's, not a measurement)."""
    import dataclasses

    from test_head import HEAD as HEAD_MODEL

    if not HEAD_MODEL.is_file():
        pytest.skip(f"no shipped head model at {HEAD_MODEL}")
    det = Detector(fixed_one, window_hw=(256, 320), head_model=HEAD_MODEL)
    st = GuidedStage(det, rig, full_every=4, staggered=True, pose_every=0)
    fs = _frames()
    tool = np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)
    st.detect_frameset(fs)                         # k = 1: the whole frame everywhere
    st.observe(_rec([tool]))                       # just after a whole pass: confirmed everywhere
    assert np.isfinite(st._axes[0]).all()
    st._confirmed[0][3] -= 10                      # the pose model has not seen it in view 3 lately
    whole, full, jobs, follow, read = st._plan_for(fs)
    assert not whole and full == [2]               # k = 2: view 2's whole frame
    assert jobs == [(0, 3)]
    assert follow == [(0, 0), (0, 1), (0, 4)]
    out = st.detect_frameset(fs)
    assert st.followed >= 1
    for v, dets in enumerate(out):
        for d in dets:
            if d.cls == 0 and d.kpt_conf[3] == 0:  # followed: only in the views planned so
                assert (0, v) in follow
                assert np.isfinite(d.keypoints[:3]).all()
    # a held tool is looked for by the pose model, not followed
    held = _rec([tool])
    st.observe(dataclasses.replace(held, tools=(dataclasses.replace(held.tools[0], held=True),)))
    *_, follow, _ = st._plan_for(SimpleNamespace(images=fs.images))
    assert follow == []


def test_a_followed_tool_that_has_gone_is_not_followed_on(sim5, rig5):
    """Between full passes the head model alone follows a tracked tool. Once the tool is
    withdrawn its crops hold only the box floor; their heatmaps spread out (head.add_peaks), so
    no detection is made of them and the tracker holds the tool, then drops it, instead of
    keeping a phantom tool where it was (the fake clip, 10 views: 44 such poses in 300 frame
    sets before)."""
    import dataclasses

    from appliance.sim.motion import BeanDrop
    from test_head import HEAD as HEAD_MODEL, POSE

    if not HEAD_MODEL.is_file():
        pytest.skip(f"no shipped head model at {HEAD_MODEL}")
    det = Detector(POSE, input_hw=(192, 256), window_hw=(160, 224), head_model=HEAD_MODEL)
    assert det.head.has_peaks
    scene = BeanDrop(seed=3).scene(2.0)
    there = sim5.render(scene)
    gone = sim5.render(dataclasses.replace(scene, graspers=()))
    truth = there.truth.keypoints_3d[0]

    def followed(images, gate=None):
        st = GuidedStage(det, rig5, full_every=4, staggered=True, pose_every=0)
        st.follow_min_peak = st.follow_min_peak if gate is None else gate
        st.detect_frameset(SimpleNamespace(images=lambda: there.images))     # k = 1: whole frames
        st.observe(_rec([truth], shaft_dir=-there.truth.shaft_axis[0]))     # found everywhere
        *_, follow, _ = st._plan_for(SimpleNamespace(images=lambda: images))
        assert len(follow) >= 3, follow
        out = st.detect_frameset(SimpleNamespace(images=lambda: images))
        return {v: [d for d in o if d.cls == 0 and d.kpt_conf[3] == 0] for v, o in enumerate(out)}

    seen = followed(there.images)
    near = [v for v, ds in seen.items() for d in ds
            if np.linalg.norm(d.keypoints[2] - there.truth.keypoints_2d[v, 0, 2]) <= 6.0]
    assert len(near) >= 3 and all(d.head_peak >= 0.15 for ds in seen.values() for d in ds), seen
    assert sum(map(len, followed(gone.images).values())) == 0
    assert sum(map(len, followed(gone.images, 0.0).values())) >= 3     # what the gate stops


def test_a_followed_crop_is_placed_where_the_tool_is_heading(fixed_one, rig):
    """follow_lead: a tool tracked in two frame sets in a row has its next crops placed its last
    move ahead in every view (the wrist and the shaft point); a tool seen once, where it was;
    lead 0, where it was. At 30 fps the head model then seldom needs a second look (the fake
    clip, 5 views: 565 crops read twice against 2920 in 1800 frame sets)."""
    tool = np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)
    step = np.array([3.0, -2.0, 1.0])
    placed = {}
    for lead in (0.0, 1.0, 0.5):
        st = GuidedStage(Detector(fixed_one, window_hw=(256, 320)), rig, full_every=4, staggered=True,
                         tuning=DetectorConfig(follow_lead=lead))
        st.observe(_rec([tool]))
        first = st._axes[0].copy()
        np.testing.assert_allclose(first, st._seen[0])           # seen once: no move to lead by
        st.observe(_rec([tool + step]))
        now = rig.project(np.stack([tool[2] + step, tool[2] + step - st.shaft_mm * np.array([0, 0, 1.0])]))
        np.testing.assert_allclose(st._seen[0], now, atol=1e-9)
        placed[lead] = st._axes[0]
        np.testing.assert_allclose(placed[lead], now + lead * (now - first), atol=1e-9)
    assert np.abs(placed[1.0] - placed[0.0]).max() > 2.0          # the step moves it by pixels


def test_pose_every_needs_a_head_model(fixed_one, rig):
    st = GuidedStage(Detector(fixed_one, window_hw=(256, 320)), rig, full_every=4, pose_every=0)
    assert st.pose_every == 1                      # nothing to follow with: windows as before


def test_defer_full_runs_a_views_whole_frame_after_the_pose(fixed_one, rig):
    """defer_full: the staggered view's whole frame is left for observe(), after the frame set's
    pose is out; the head model follows the tool in that view meanwhile, and the whole frame's
    beans count from the next frame set on. A search (nothing tracked) does not wait."""
    from test_head import HEAD as HEAD_MODEL

    if not HEAD_MODEL.is_file():
        pytest.skip(f"no shipped head model at {HEAD_MODEL}")
    det = Detector(fixed_one, window_hw=(256, 320), head_model=HEAD_MODEL)
    st = GuidedStage(det, rig, full_every=4, staggered=True, pose_every=0, defer_full=True,
                     tuning=DetectorConfig(defer_async=False))
    fs = _frames()
    tool = np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)
    st.detect_frameset(fs)                         # k = 1: the whole frame everywhere, now
    assert st._deferred is None
    st.observe(_rec([tool]))
    whole, full, jobs, follow, read = st._plan_for(fs)
    assert not whole and full == [2]               # k = 2: view 2's whole frame, later
    assert jobs == [] and (0, 2) in follow         # ... and the head model follows the tool there
    st._beans[2] = []
    out = st.detect_frameset(fs)
    assert [d for d in out[2] if d.cls == 1] == []  # no whole frame yet: view 2's held beans
    assert st._deferred is not None and st._deferred[1] == [2]
    st.observe(_rec([tool]))                       # the pose is out: now view 2's whole frame
    assert st._deferred is None
    assert len([d for d in st._beans[2] if d.cls == 1]) == 2   # the fixed model's two beans
    # nothing tracked: the search's whole frames are needed now
    st.observe(_rec([]))
    st._force_full = False
    *_, read = st._plan_for(fs)
    assert st._searching()
    st._beans = [[] for _ in range(len(rig))]
    st.detect_frameset(fs)
    assert st._deferred is None
    assert all(len(st._beans[v]) == 2 for v in range(len(rig)) if read[v])


def test_defer_async_starts_the_deferred_whole_frame_on_a_worker_and_counts_it_in_observe(fixed_one, rig):
    """defer_async: the deferred whole frame starts on the worker thread as soon as it is
    deferred (beside the reconstruction) and counts where it would without: in observe()."""
    from test_head import HEAD as HEAD_MODEL

    if not HEAD_MODEL.is_file():
        pytest.skip(f"no shipped head model at {HEAD_MODEL}")
    det = Detector(fixed_one, window_hw=(256, 320), head_model=HEAD_MODEL, narrow_calls=2)
    st = GuidedStage(det, rig, full_every=4, staggered=True, pose_every=0, defer_full=True)
    assert st.defer_async                          # config.Detector's default
    fs = _frames()
    tool = np.array([[5, 0, 10], [-5, 0, 10], [0, 10, 15], [0, 40, 30]], float)
    st.detect_frameset(fs)                         # k = 1: the whole frame everywhere
    st.observe(_rec([tool]))
    st._beans[2] = []
    out = st.detect_frameset(fs)                   # k = 2: view 2's whole frame, on the worker
    assert [d for d in out[2] if d.cls == 1] == []  # not in this frame set's detections
    assert st._deferred is None and st._pending is not None and st._pending[2] == [2]
    assert st._pending[0].result(timeout=30) is not None
    assert [d for d in st._beans[2] if d.cls == 1] == []      # done, not counted yet
    st.observe(_rec([tool]))                       # the pose is out: now it counts
    assert st._pending is None
    assert len([d for d in st._beans[2] if d.cls == 1]) == 2   # the fixed model's two beans
    assert GuidedStage(Detector(fixed_one, window_hw=(256, 320), head_model=HEAD_MODEL, refine=True), rig,
                       full_every=4, staggered=True, pose_every=0, defer_full=True).defer_async is False
