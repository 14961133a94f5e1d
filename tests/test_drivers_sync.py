"""drivers.sync: tolerance grouping, skew, missing views delivered (not held), hardware mode."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.source import Frame
from drivers.sync import HardwareSync, SkewMeter, SoftwareSync, make_frameset

MS = 1_000_000
PERIOD = 33_333_333          # 30 fps
IMG = np.zeros((2, 2, 3), np.uint8)
CALISCOPE = (Path(__file__).parents[2] / "shared" / "data" / "caliscope" / "post_optimization"
             / "calibration" / "extrinsic")


def frame(cam: str, t_ns: int, seq: int = 0) -> Frame:
    return Frame(cam, IMG, t_ns, seq)


def interleave(offsets_ns: dict[str, int], n: int, jitter_ns: int = 0, seed: int = 0,
               drop: dict[str, range] | None = None) -> list[Frame]:
    """n frames per camera at 30 fps, camera c offset by offsets_ns[c], in arrival (capture) order."""
    rng = np.random.default_rng(seed)
    frames = []
    for cam, off in offsets_ns.items():
        for k in range(n):
            if drop and k in drop.get(cam, ()):
                continue
            j = int(rng.integers(-jitter_ns, jitter_ns + 1)) if jitter_ns else 0
            frames.append(frame(cam, 1_000 * MS + k * PERIOD + off + j, k))
    return sorted(frames, key=lambda f: f.capture_ns)


def test_make_frameset_reference_is_median_and_skew_relative():
    fs = make_frameset(7, ("a", "b", "c", "d"),
                       [frame("a", 100), frame("b", 130), None, frame("c", 90)])
    assert fs.capture_ns == 100 and fs.skew_ns == (0, 30, 0, -10) and fs.missing == ("c",)
    empty = make_frameset(0, ("a",), [None])
    assert empty.capture_ns == 0 and empty.missing == ("a",)


def test_groups_within_tolerance_and_measures_skew():
    offsets = {"cam0": 0, "cam1": 2 * MS, "cam2": -3 * MS}
    sync = SoftwareSync(list(offsets), tolerance_ns=PERIOD // 2)
    sets = sync.push_many(interleave(offsets, 50, jitter_ns=MS // 2)) + sync.flush()
    assert len(sets) == 50 and all(not fs.missing for fs in sets)
    assert [fs.sequence for fs in sets] == list(range(50))
    assert all(all(f.sequence == k for f in fs.frames) for k, fs in enumerate(sets))
    med = sync.skew.median_ns()
    # Median camera is cam0: the others sit at their offsets from it, within the jitter.
    for cam, off in offsets.items():
        assert abs(med[cam] - off) <= MS, (cam, med[cam])
    assert 2 * MS <= sync.skew.worst_ns() <= 4 * MS
    assert sync.stats.sets == 50 and sync.stats.incomplete == 0


def test_frames_further_apart_than_tolerance_are_not_grouped():
    offsets = {"cam0": 0, "cam1": 12 * MS}
    sync = SoftwareSync(list(offsets), tolerance_ns=10 * MS)
    sets = sync.push_many(interleave(offsets, 4)) + sync.flush()
    # Every capture becomes its own set: cam0 alone, then cam1 alone, and so on.
    assert [fs.missing for fs in sets] == [("cam1",), ("cam0",)] * 4
    assert sync.stats.missing == {"cam0": 4, "cam1": 4}
    wide = SoftwareSync(list(offsets), tolerance_ns=13 * MS)
    assert [fs.missing for fs in wide.push_many(interleave(offsets, 4)) + wide.flush()] == [()] * 4
    assert wide.skew.median_ns() == {"cam0": -6 * MS, "cam1": 6 * MS}
    assert wide.skew.report() == "skew_ms cam0=-6.00 cam1=+6.00"


def test_missing_view_delivered_as_none_without_waiting_for_it():
    offsets = {"cam0": 0, "cam1": MS, "cam2": -MS}
    # cam2 unplugged after its frame 9: nothing more from it, ever.
    frames = interleave(offsets, 30, drop={"cam2": range(10, 30)})
    sync = SoftwareSync(list(offsets), tolerance_ns=PERIOD // 2, max_wait_ns=2 * PERIOD)
    sets = sync.push_many(frames)          # no flush: only what the stream itself releases
    # Sets up to 27 are out: the stream (at frame 29) is more than 2 periods past them.
    assert len(sets) == 28
    assert all(not fs.missing for fs in sets[:10])
    assert all(fs.missing == ("cam2",) and fs.frames[2] is None for fs in sets[10:])
    assert sets[10].skew_ns[2] == 0
    assert sync.stats.missing["cam2"] == 18 and sync.stats.incomplete == 18
    assert len(sync.flush()) == 2
    # The skew of the absent camera keeps its last value, the others carry on.
    assert set(sync.skew.median_ns()) == {"cam0", "cam1", "cam2"}


def test_poll_releases_a_partial_set_when_every_camera_stalls():
    sync = SoftwareSync(["a", "b"], tolerance_ns=5 * MS, max_wait_ns=50 * MS)
    t = 10_000 * MS
    assert sync.push(frame("a", t)) == []
    assert sync.poll(t + 49 * MS) == []
    out = sync.poll(t + 50 * MS)
    assert len(out) == 1 and out[0].missing == ("b",) and out[0].capture_ns == t


def test_late_frame_is_dropped_and_counted():
    sync = SoftwareSync(["a", "b"], tolerance_ns=5 * MS, max_wait_ns=20 * MS)
    sync.push(frame("a", 0 * MS))
    out = sync.push(frame("a", 30 * MS))           # "b" gave up on for the set at 0
    assert [fs.missing for fs in out] == [("b",)]
    assert sync.push(frame("b", 1 * MS)) == []     # arrives after its set went out
    assert sync.stats.late == {"a": 0, "b": 1}
    rest = sync.push(frame("b", 31 * MS))
    assert [fs.missing for fs in rest] == [()]


def test_unknown_camera_and_bad_arguments():
    sync = SoftwareSync(["a", "b"], tolerance_ns=MS)
    with pytest.raises(ValueError, match=r"^frame from unknown camera 'c'; this synchroniser has \['a', 'b'\]$"):
        sync.push(frame("c", 0))
    with pytest.raises(ValueError, match=r"^tolerance_ns must be > 0, got 0$"):
        SoftwareSync(["a"], tolerance_ns=0)
    with pytest.raises(ValueError, match=r"^camera names must be unique, got \['a', 'a'\]$"):
        SoftwareSync(["a", "a"], tolerance_ns=MS)


def test_hardware_sync_groups_by_trigger_sequence():
    sync = HardwareSync(["a", "b", "c"], max_lag=2)
    out = []
    # Arrival order differs per camera; skew comes from capture times, grouping from sequence.
    for cam, seq, t in [("a", 0, 100), ("c", 0, 140), ("b", 0, 90), ("a", 1, 200), ("b", 1, 210),
                        ("a", 2, 300), ("c", 1, 235), ("b", 2, 290), ("a", 3, 400), ("b", 3, 390),
                        ("a", 4, 500), ("b", 4, 505)]:
        out += sync.push(frame(cam, t * MS, seq))
    assert [(fs.sequence, fs.missing) for fs in out] == [(0, ()), (1, ()), (2, ("c",))]
    assert out[0].skew_ns == (0, -10 * MS, 40 * MS)
    assert [fs.sequence for fs in sync.flush()] == [3, 4]
    assert sync.push(frame("c", 900, 2)) == [] and sync.stats.late["c"] == 1


def test_hardware_sync_poll_by_wall_clock():
    sync = HardwareSync(["a", "b"], max_lag=100, max_wait_ns=30 * MS)
    sync.push(frame("a", 1_000 * MS, 5))
    assert sync.poll(1_029 * MS) == []
    assert [(fs.sequence, fs.missing) for fs in sync.poll(1_030 * MS)] == [(5, ("b",))]


def test_skew_meter_window_is_a_running_median():
    meter = SkewMeter(["a", "b"], window=3)
    for skew in (10, 1000, 20, 30, 40):
        meter.update(make_frameset(0, ("a", "b"), [frame("a", skew), frame("b", -skew)]))
    # Last three skews of a: 20, 30, 40 around a median reference of 0.
    assert meter.median_ns() == {"a": 30, "b": -30}


def test_caliscope_timestamps_regroup_into_their_sync_index():
    """The real recording: software sync over its timestamps rebuilds its own frame sets."""
    if not CALISCOPE.is_dir():
        pytest.skip(f"{CALISCOPE} not present")
    from drivers.replay import load_recording
    rec = load_recording(CALISCOPE)
    frames = sorted((Frame(r.camera, IMG, r.capture_ns, r.sync_index)
                     for _, rows in rec.sets for r in rows.values()), key=lambda f: f.capture_ns)
    # Within a sync_index the views spread up to 19.9 ms; sets are 147 ms or more apart.
    sync = SoftwareSync(rec.cameras, tolerance_ns=50 * MS)
    sets = sync.push_many(frames) + sync.flush()
    assert [{f.sequence for f in fs.frames} for fs in sets] == [{i} for i, _ in rec.sets]
    assert sync.stats.incomplete == 0
    # A 10 ms tolerance is tighter than this rig's sync: some views fall out of their set.
    tight = SoftwareSync(rec.cameras, tolerance_ns=10 * MS)
    tight.push_many(frames)
    tight.flush()
    assert tight.stats.incomplete > 0 and tight.stats.missing["cam_3"] > 0


def test_frameset_images_decodes_only_what_is_read_and_exactly():
    """images(read) decodes the views asked for (side by side) to the same pixels as one
    cv2.imdecode each, leaves the others encoded, and keeps a missing or undecodable view None."""
    import cv2

    from drivers.source import EncodedFrame, FrameSet

    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 255, (48, 64, 3), np.uint8) for _ in range(4)]
    jpegs = [cv2.imencode(".jpg", im)[1].tobytes() for im in imgs]
    frames = tuple(EncodedFrame(f"cam{v}", j, 0, 7) for v, j in enumerate(jpegs[:3])) + (
        EncodedFrame("cam3", b"not a jpeg", 0, 7), None)
    fs = FrameSet(7, 0, tuple(f"cam{v}" for v in range(5)), frames)
    out = fs.images([True, False, True, True, True])
    assert out[1] is None and not frames[1].decoded
    for v in (0, 2):
        assert np.array_equal(out[v], cv2.imdecode(np.frombuffer(jpegs[v], np.uint8), cv2.IMREAD_COLOR))
    assert out[3] is None and frames[3].decoded          # bad bytes: tried once, None
    assert out[4] is None                                 # missing view
    assert np.array_equal(fs.images()[1], cv2.imdecode(np.frombuffer(jpegs[1], np.uint8), cv2.IMREAD_COLOR))


def pulses(cams: dict[str, int], n: int, skip: dict[str, int] | None = None, t0: int = 1_000 * MS) -> list[Frame]:
    """Triggered frames: pulse k at t0 + k * PERIOD, camera c numbering its frames from 0 and
    exposed cams[c] ns after the pulse; skip[c] = k: that camera misses pulse k (its sequence
    then runs one behind the others)."""
    out = []
    for cam, off in cams.items():
        seq = 0
        for k in range(n):
            if skip and skip.get(cam) == k:
                continue
            out.append(frame(cam, t0 + k * PERIOD + off, seq))
            seq += 1
    return sorted(out, key=lambda f: (f.capture_ns, f.camera))


def test_hardware_sync_takes_out_a_frame_not_exposed_with_the_others():
    sync = HardwareSync(["a", "b", "c"], tolerance_ns=2 * MS, period_ns=PERIOD)
    frames = pulses({"a": 0, "b": 300_000, "c": 100_000}, 6)
    # c's frame 3 came 9 ms late: not a pulse off, not with the others either.
    frames = [frame("c", f.capture_ns + 9 * MS, 3) if (f.camera, f.sequence) == ("c", 3) else f for f in frames]
    sets = sync.push_many(frames) + sync.flush()
    assert [(fs.sequence, fs.missing) for fs in sets] == [(0, ()), (1, ()), (2, ()), (3, ("c",)), (4, ()), (5, ())]
    assert sync.stats.out_of_tolerance == {"a": 0, "b": 0, "c": 1} and sync.stats.slips["c"] == 0
    assert max(abs(s) for fs in sets for s in fs.skew_ns) <= 300_000


def test_hardware_sync_renumbers_a_camera_that_missed_a_pulse():
    """b misses pulse 2: from then on its frame N is pulse N+1. The set of pulse 2 shows it a
    period late; it is renumbered by one, and every later set is whole and in step again."""
    sync = HardwareSync(["a", "b", "c"], max_lag=2, tolerance_ns=2 * MS, period_ns=PERIOD)
    sets = sync.push_many(pulses({"a": 0, "b": 50_000, "c": -50_000}, 10, skip={"b": 2})) + sync.flush()
    assert [fs.sequence for fs in sets] == list(range(10))
    assert [fs.missing for fs in sets] == [(), (), ("b",)] + [()] * 7
    assert sync.stats.slips == {"a": 0, "b": 1, "c": 0} and sync.offsets["b"] == 1
    assert sync.stats.out_of_tolerance["b"] == 0
    assert all(abs(s) <= 50_000 for fs in sets for s in fs.skew_ns)
    # A reopened camera is numbered afresh by its source: its correction is forgotten.
    sync.reset_camera("b")
    assert sync.offsets["b"] == 0


def test_hardware_sync_without_tolerance_groups_by_sequence_alone():
    sync = HardwareSync(["a", "b", "c"])
    sets = sync.push_many(pulses({"a": 0, "b": 0, "c": 0}, 5, skip={"b": 2})) + sync.flush()
    # Without the check, b's frames stay one pulse off from set 2 on (what the check is for).
    assert sets[3].skew_ns[1] == PERIOD and sync.stats.slips["b"] == 0


def test_sync_meter_skew_drift_jitter_and_drops():
    from drivers.sync_meter import SyncMeter

    meter = SyncMeter(["a", "b", "c"], tolerance_ns=4 * MS, window=300)
    rng = np.random.default_rng(1)
    for k in range(300):
        t = 1_000 * MS + k * PERIOD
        drift = int(k / 299 * 6 * MS)                      # c walks 6 ms away over 10 s
        frames = [frame("a", t + int(rng.normal(0, 200_000)), k), frame("b", t + 1 * MS, k),
                  None if k in (100, 101, 102) else frame("c", t + drift, k)]
        meter.update(make_frameset(k, ("a", "b", "c"), frames))
    fig = meter.figures()
    a, b, c = (fig.cameras[x] for x in "abc")
    assert a.frames == 300 and c.frames == 297 and c.dropped == 3 and a.dropped == 0
    assert a.interval_ms == pytest.approx(33.33, abs=0.05) and a.jitter_ms == pytest.approx(0.28, abs=0.05)
    assert b.jitter_ms == pytest.approx(0.0, abs=1e-6) and b.skew_ms == pytest.approx(0.0, abs=0.6)
    assert c.drift_ms == pytest.approx(4.0, abs=0.5)      # median of the last third less the first's
    # its last frames are 6 ms off too: over the tolerance at p95, not at the median
    assert [(w.camera, w.kind) for w in fig.warnings] == [("c", "skew_p95"), ("c", "drift")]
    assert fig.span_s == pytest.approx(299 * PERIOD / 1e9, abs=0.01)   # set times: medians of the views
    d = fig.to_dict()
    assert d["cameras"]["c"]["dropped"] == 3 and d["warnings"][1]["kind"] == "drift"
    assert fig.line().startswith("skew_ms a=")


def test_sync_meter_warns_of_a_counter_only_while_it_grows():
    from drivers.sync_meter import SyncMeter

    meter = SyncMeter(["a", "b"], tolerance_ns=4 * MS, window=10)

    def feed(n, start):
        for k in range(start, start + n):
            meter.update(make_frameset(k, ("a", "b"), [frame("a", k * PERIOD, k), frame("b", k * PERIOD, k)]))

    feed(10, 0)
    assert meter.figures({"a": {"slips": 0}}).warnings == ()
    feed(1, 10)
    assert [w.kind for w in meter.figures({"a": {"slips": 1}}).warnings] == ["slips"]
    feed(5, 11)
    assert [w.kind for w in meter.figures({"a": {"slips": 1}}).warnings] == ["slips"]   # still in the window
    feed(10, 16)
    assert meter.figures({"a": {"slips": 1}}).warnings == ()                           # it left the window


def test_sync_meter_tells_a_view_out_of_its_set_from_a_dropped_one():
    from drivers.sync_meter import SyncMeter

    cams = ("a", "b", "c")
    meter = SyncMeter(cams, tolerance_ns=4 * MS, window=100)
    sync = SoftwareSync(cams, tolerance_ns=4 * MS)
    # c 6 ms late on frames 10-12 (split off into sets of their own); frames 20, 21 of b lost.
    frames = [frame(c, 1_000 * MS + k * PERIOD + (6 * MS if c == "c" and k in (10, 11, 12) else 0), k)
              for k in range(60) for c in cams if not (c == "b" and k in (20, 21))]
    for fs in sync.push_many(frames) + sync.flush():
        meter.update(fs)
    fig = meter.figures()
    assert (fig.cameras["c"].split, fig.cameras["c"].dropped) == (3, 0)
    assert (fig.cameras["b"].split, fig.cameras["b"].dropped) == (0, 2)
    assert [(w.camera, w.kind) for w in fig.warnings] == [("c", "split")]


def test_caliscope_sync_figures(caliscope_dir):
    """The real recording's frame sets: per-camera skew and interval as the live stats show them."""
    from drivers.replay import load_recording
    from drivers.sync_meter import sync_figures

    rec = load_recording(caliscope_dir / "calibration" / "extrinsic")
    frames = sorted((Frame(r.camera, IMG, r.capture_ns, r.sequence)
                     for _, rows in rec.sets for r in rows.values()), key=lambda f: f.capture_ns)
    sync = SoftwareSync(rec.cameras, tolerance_ns=50 * MS)
    sets = sync.push_many(frames) + sync.flush()
    fig = sync_figures(sets, rec.cameras, 50 * MS)
    assert {c: v.frames for c, v in fig.cameras.items()} == {c: 57 for c in rec.cameras}
    assert all(v.dropped == 0 for v in fig.cameras.values())
    assert all(v.interval_ms == pytest.approx(166.8, abs=0.3) for v in fig.cameras.values())
    # Four views around their median: each camera's median offset is under 0.1 ms, its p95 3.7-8.8 ms
    # (software-synced at 6 fps; the views of one set spread up to 19.9 ms).
    assert fig.worst == "cam_3" and abs(fig.skew_ms) < 0.1 and 3.0 < fig.skew_p95_ms < 10.0
    assert all(abs(v.drift_ms) < 0.5 for v in fig.cameras.values())
    assert fig.warnings == ()
    # The same sets against a 1 ms tolerance: what the journal and STATUS= would say.
    tight = sync_figures(sets, rec.cameras, 1 * MS)
    assert {(w.camera, w.kind) for w in tight.warnings} == {(c, "skew_p95") for c in rec.cameras}
    # Grouped at that tolerance instead, views fall out of their sets: said as such.
    strict = SoftwareSync(rec.cameras, tolerance_ns=5 * MS)
    split = sync_figures(strict.push_many(frames) + strict.flush(), rec.cameras, 5 * MS)
    assert {w.kind for w in split.warnings} == {"split"} and sum(v.split for v in split.cameras.values()) > 10
