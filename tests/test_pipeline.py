"""The loop on the fake array with the oracle detector: it keeps its rate and says
what happened when views stop, detections vanish or a display sends nonsense."""
import sys
import time

import numpy as np
import pytest

from appliance.config import parse_config
from drivers.fake import clip_frame
from appliance.pipeline.loop import Pipeline
from appliance.sim.clip import render_clip
from appliance.publish.schema import ControlMessage
from appliance.pipeline.stats import Degrader
from loopback import free_port as _port


@pytest.fixture(scope="module")
def cfg():
    return parse_config({"detector": {"type": "oracle"},
                         "source": {"fake": {"clip_frames": 20, "fps": 20}},
                         "zenoh": {"listen": [f"tcp/127.0.0.1:{_port()}"]},
                         "pipeline": {"warmup_frames": 2}})


@pytest.fixture(scope="module")
def clip(cfg):
    return render_clip(cfg)


def test_frames_flow_and_poses_match_truth(cfg, clip):
    p = Pipeline(cfg, clip=clip)
    seen, switch = [], []
    p.publisher = type("Capture", (), {"publish_pose": lambda self, m: seen.append(m) or True,
                                       "publish_view": lambda self, *a: switch.append(sys.getswitchinterval())})()
    before = sys.getswitchinterval()
    p.run(duration_s=3.0)
    # the GIL changes hands every pipeline.switch_interval_ms while the loop runs, as before after
    assert set(switch) == {cfg.pipeline.switch_interval_ms / 1e3} and sys.getswitchinterval() == before
    s = p.status()
    assert s.frames_processed >= 30
    assert s.frames_in >= s.frames_processed
    assert s.stages["detect"].median_ms == s.stages["detect"].median_ms  # measured, not NaN
    # the published wrist is where the simulator put it (oracle, exact rig; One-Euro lag aside)
    errs = []
    for m in seen:
        truth = clip.truths[clip_frame(m.seq, len(clip.truths), bounce=True)]   # replay = "bounce"
        for t in m.tools:
            if t.keypoints_mm[2] is not None and not t.held:
                errs.append(np.linalg.norm(np.array(t.keypoints_mm[2]) - truth.keypoints_3d[0, 2]))
    assert len(errs) > 20
    assert np.median(errs) < 3.0
    assert p.errors == []


def test_a_view_that_stops_is_reported_and_the_loop_goes_on(cfg, clip):
    p = Pipeline(cfg, clip=clip)
    p.source.stalled = {"left2", "left4"}
    p.run(duration_s=2.0)
    s = p.status()
    assert s.frames_processed >= 20
    assert s.views_missing["left2"] >= 20 and s.views_missing["left4"] >= 20
    assert s.views_missing["left0"] == 0


def test_no_detections_and_one_view_only(cfg, clip):
    p = Pipeline(cfg, clip=clip)
    p.source.stalled = {"left1", "left2", "left3", "left4"}  # only one view: nothing to triangulate
    p.run(duration_s=1.5)
    s = p.status()
    assert s.frames_processed >= 10
    assert p.errors == []


def test_control_moves_a_viewpoint(cfg, clip):
    p = Pipeline(cfg, clip=clip)
    import threading

    t = threading.Thread(target=p.run, kwargs={"duration_s": 2.0})
    t.start()
    p.first_done.wait(5)
    p.on_control(ControlMessage(name="top", eye=(0, 0, 150), target=(0, 0, 0), fov_deg=70))
    p.on_control(ControlMessage(name="side", eye=(100, -150, 90), target=(0, 0, 0), fov_deg=50))
    t.join()
    names = [vp.name for vp in p.novel.viewpoints]
    assert names == ["side", "top"]
    assert p.novel.viewpoints[0].eye == (100, -150, 90)
    shown = p.status().viewpoints       # what the status queryable and stats say
    assert shown["side"] == {"eye": [100.0, -150.0, 90.0], "target": [0.0, 0.0, 0.0], "fov_deg": 50.0}
    assert shown["top"]["eye"] == [0.0, 0.0, 150.0]


def test_guided_model_run_reports_its_passes(cfg, clip):
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[1] / "models" / "easyvis-pose.onnx"
    if not shipped.is_file():
        pytest.skip(f"no shipped model at {shipped}")
    d = cfg.detector.model_copy(update={"type": "onnx", "model": str(shipped), "full_every": 3,
                                        "window": [160, 224]})
    p = Pipeline(cfg.model_copy(update={"detector": d}), clip=clip)
    p.run(duration_s=3.0)
    s = p.status()
    passes = s.detector_passes
    # every frame set taken was detected once; one or two may still be in render when it stops
    assert s.frames_processed >= 5
    assert 0 <= passes["full"] + passes["windows"] - s.frames_processed <= 2
    assert passes["windows"] >= passes["full"] >= 1
    from appliance.pipeline.stats import LoopStats

    assert f"(full {passes['full']} windows {passes['windows']})" in LoopStats(p.rig.names).line(s.model_dump())
    assert p.errors == []


def test_a_slow_detect_does_not_degrade_the_render(cfg, clip):
    """Over budget because detect is slow (60 ms a frame set, budget 33 ms): stale frame
    sets are dropped, and every processed one is still rendered, at full size."""
    p = Pipeline(cfg, clip=clip)
    fast = p.detector.detect_frameset
    p.detector.detect_frameset = lambda fs: (time.sleep(0.06), fast(fs))[1]
    poses, views = [], []
    p.publisher = type("Capture", (), {"publish_pose": lambda self, m: poses.append(m) or True,
                                       "publish_view": lambda self, n, j, meta: views.append(meta) or True})()
    p.run(duration_s=3.0)
    s = p.status()
    assert s.deadline_misses > 10 and s.frames_dropped > 10
    assert s.degrade_level == 0
    assert {(v.width, v.height) for v in views} == {(640, 480)}
    assert len(views) >= len(poses) - 2


def test_degrader_levels():
    d = Degrader(budget_ms=30.0)
    assert [d.update(40.0) for _ in range(7)] == [0, 0, 1, 1, 1, 2, 2]
    assert d.update(20.0) == 2               # under budget, but not under 60 % of it
    assert [d.update(10.0) for _ in range(60)][-2:] == [2, 1]
    d.update(40.0)
    d.update(10.0)                           # an interruption restarts the count
    assert d.update(40.0) == 1


def test_bench_cpu_share_splits_core_ms_by_thread():
    from appliance.lab.bench_pipeline import cpu_share, thread_cpu_s

    before = {1: 1.0, 2: 0.5, 3: 0.0}
    after = {1: 3.0, 2: 0.5, 3: 1.0, 4: 0.2}          # thread 4 started meanwhile
    got = cpu_share(before, after, {1: "MainThread", 3: "render"}, frames=100)
    assert got == {"core_ms_per_frame_set": 32.0, "by_thread": {"MainThread": 20.0, "other": 2.0, "render": 10.0}}
    import threading
    assert threading.get_native_id() in thread_cpu_s()


def test_a_frame_set_that_waited_long_gives_way_to_the_next(cfg, clip):
    """catch_next_ms: the newest frame set arrived most of a frame interval ago, so the main
    thread waits for the next one, takes it and counts the older as dropped; one that is
    fresh, or with catch_next_ms 0, is taken at once."""
    import threading

    p = Pipeline(cfg.model_copy(update={"pipeline": cfg.pipeline.model_copy(update={"catch_next_ms": 20.0})}),
                 clip=clip)
    p.period_ns = 50_000_000                                   # frame sets every 50 ms
    now = time.monotonic_ns()
    p.frames.put(("old", now - 40_000_000))                    # next due in 10 ms: wait for it
    threading.Timer(0.005, lambda: p.frames.put(("new", time.monotonic_ns()))).start()
    assert p._next_frameset() == "new"
    assert (p.caught_next, p.stats.dropped) == (1, 1)
    p.frames.put(("fresh", time.monotonic_ns()))               # next due in 50 ms: take this one
    assert p._next_frameset() == "fresh" and p.caught_next == 1
    off = Pipeline(cfg, clip=clip)
    off.cfg = cfg.model_copy(update={"pipeline": cfg.pipeline.model_copy(update={"catch_next_ms": 0.0})})
    off.period_ns = 50_000_000
    off.frames.put(("old", time.monotonic_ns() - 40_000_000))
    assert off._next_frameset() == "old" and off.caught_next == 0
    # a replay as fast as it decodes is not a camera's cadence: never wait there
    fast = Pipeline(p.cfg, clip=clip, realtime=False)
    fast.period_ns = 50_000_000
    fast.frames.put(("old", time.monotonic_ns() - 40_000_000))
    assert fast._next_frameset() == "old" and fast.caught_next == 0


def _run_in_thread(p, duration_s):
    import threading

    t = threading.Thread(target=p.run, kwargs={"duration_s": duration_s})
    t.start()
    return t


def test_every_view_gone_is_no_views_not_a_frame_rate(cfg, clip):
    """All five cameras deliver nothing: the fake array's frame sets come empty. None is processed,
    none is counted as such, the rate is 0 and the stats say for how long no view came."""
    p = Pipeline(cfg, clip=clip)
    p.source.stalled = set(p.source.cameras)
    poses = []
    p.publisher = type("Capture", (), {"publish_pose": lambda self, m: poses.append(m) or True,
                                       "publish_view": lambda self, *a: True})()
    p.run(duration_s=2.0)
    s = p.status()
    assert (s.frames_in, s.frames_processed, s.fps, poses) == (0, 0, 0.0, [])
    assert s.frames_empty >= 25 and s.views_now == 0
    assert s.missing_now == ["left0", "left1", "left2", "left3", "left4"]
    assert s.no_views_s is not None and s.no_views_s >= 1.5
    assert p.stats.line(s.model_dump()).startswith(
        f"  NO VIEWS for 2 s (cameras left0, left1, left2, left3, left4) | in 0 done 0 empty {s.frames_empty}")
    assert p.errors == []


def test_one_view_vanishes_and_returns(cfg, clip):
    p = Pipeline(cfg, clip=clip)
    t = _run_in_thread(p, 4.0)
    assert p.first_done.wait(10)
    time.sleep(0.5)
    p.source.stalled = {"left3"}
    time.sleep(1.0)
    gone = p.status()
    p.source.stalled = set()
    time.sleep(1.0)
    back = p.status()
    t.join()
    assert (gone.views_now, gone.missing_now, gone.no_views_s) == (4, ["left3"], None)
    assert gone.views_missing["left3"] >= 10
    assert (back.views_now, back.missing_now) == (5, [])
    assert back.frames_processed - gone.frames_processed >= 10      # the loop went on throughout
    assert p.errors == []


def test_the_whole_array_gone_for_3_s_the_pose_resumes_within_1_s(cfg, clip):
    p = Pipeline(cfg, clip=clip)
    poses = []
    p.publisher = type("Capture", (), {
        "publish_pose": lambda self, m: poses.append((time.monotonic(), m)) or True,
        "publish_view": lambda self, *a: True})()
    t = _run_in_thread(p, 7.0)
    assert p.first_done.wait(10)
    time.sleep(1.0)
    p.source.stalled = set(p.source.cameras)
    gone_at = time.monotonic()
    time.sleep(3.0)
    during = p.status()
    p.source.stalled = set()
    back_at = time.monotonic()
    t.join()
    assert during.views_now == 0 and during.no_views_s >= 2.0 and during.fps == 0.0
    assert not [m for at, m in poses if gone_at + 0.2 < at < back_at]      # nothing published meanwhile
    live = [at for at, m in poses if at > back_at and any(not tl.held and tl.keypoints_mm[2] is not None
                                                        for tl in m.tools)]
    assert live and live[0] - back_at < 1.0, live[:1]
    assert p.status().no_views_s is None
    assert p.errors == []
