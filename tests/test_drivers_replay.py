"""drivers.record + drivers.replay: our sessions round-trip; the real caliscope recording plays back."""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.record import SessionWriter, camera_filename
from drivers.replay import ReplaySource, load_recording
from drivers.source import CameraInfo, Frame, SourceError
from drivers.sync import SkewMeter, make_frameset

MS = 1_000_000
CALISCOPE = (Path(__file__).parents[2] / "shared" / "data" / "caliscope" / "post_optimization"
             / "calibration" / "extrinsic")
CAMS = [CameraInfo("array0/cam0", 160, 120, 50.0, "/dev/easyvis/array0/cam0", "EV0-CAM0"),
        CameraInfo("array0/cam1", 160, 120, 50.0, "/dev/easyvis/array0/cam1", "EV0-CAM1"),
        CameraInfo("array0/cam2", 96, 64, 50.0, "/dev/easyvis/array0/cam2", "EV0-CAM2")]
N_SETS = 12
T0 = 5_000_000 * MS


def image(cam: int, k: int, info: CameraInfo) -> np.ndarray:
    """A smooth, frame-specific picture (JPEG keeps it within a few levels)."""
    y, x = np.mgrid[0:info.height, 0:info.width]
    b = x * 180 // info.width + 5 * k
    g = y * 180 // info.height + 20 * cam
    r = np.full_like(x, 40 + 15 * k)
    return np.dstack([b, g, r]).astype(np.uint8)


def recorded_sets():
    """Frame sets at 50 fps, per-camera skew 0/+1/-2 ms; cam1 misses set 5."""
    sets = []
    for k in range(N_SETS):
        frames = []
        for c, info in enumerate(CAMS):
            if c == 1 and k == 5:
                frames.append(None)
                continue
            t = T0 + k * 20 * MS + (0, 1, -2)[c] * MS
            frames.append(Frame(info.name, image(c, k, info), t, 100 + k))
        sets.append(make_frameset(k, [c.name for c in CAMS], frames))
    return sets


@pytest.fixture
def session(tmp_path: Path) -> Path:
    d = tmp_path / "session"
    cfg = tmp_path / "box.toml"
    cfg.write_text('[box]\nname = "test"\n')
    cal = tmp_path / "calibration.toml"
    cal.write_text("[cam_0]\nsize = [160, 120]\n")
    with SessionWriter(d, CAMS, config_path=cfg, calibration_path=cal) as w:
        for fs in recorded_sets():
            w.write(fs)
    return d


def test_session_layout(session: Path):
    assert sorted(p.name for p in session.iterdir()) == sorted(
        ["session.json", "timestamps.csv", "box.toml", "calibration.toml",
         "array0_cam0.mjpeg", "array0_cam1.mjpeg", "array0_cam2.mjpeg"])
    meta = json.loads((session / "session.json").read_text())
    assert meta["format"] == "easyvis-session" and meta["version"] == 2 and meta["complete"]
    assert meta["frame_sets"] == N_SETS and meta["fps"] == 50.0
    assert [c["frames"] for c in meta["cameras"]] == [12, 11, 12]
    assert meta["cameras"][1] == {"name": "array0/cam1", "file": "array0_cam1.mjpeg", "width": 160,
                                  "height": 120, "fps": 50.0, "device": "/dev/easyvis/array0/cam1",
                                  "serial": "EV0-CAM1", "frames": 11}
    assert (meta["config"], meta["calibration"]) == ("box.toml", "calibration.toml")
    assert meta["start_ns"] == T0 - 0 and meta["end_ns"] == T0 + 11 * 20 * MS
    with open(session / "timestamps.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["sync_index", "camera", "capture_ns", "sequence", "offset", "size"]
    assert [r[:5] for r in rows[1:4]] == [["0", "array0/cam0", str(T0), "100", "0"],
                                         ["0", "array0/cam1", str(T0 + MS), "100", "0"],
                                         ["0", "array0/cam2", str(T0 - 2 * MS), "100", "0"]]
    assert len(rows) == 1 + 35
    # each camera's file is its JPEGs back to back, each where its row says
    for cam in ("array0/cam0", "array0/cam2"):
        data = (session / camera_filename(cam)).read_bytes()
        mine = [(int(r[4]), int(r[5])) for r in rows[1:] if r[1] == cam]
        assert [o for o, _ in mine] == list(np.cumsum([0] + [n for _, n in mine[:-1]]))
        assert sum(n for _, n in mine) == len(data)
        assert all(data[o:o + 2] == b"\xff\xd8" and data[o + n - 2:o + n] == b"\xff\xd9" for o, n in mine)


def test_replay_gives_back_what_was_recorded(session: Path):
    src = ReplaySource(session, realtime=False)
    src.open()
    assert [(c.name, c.width, c.height, c.serial) for c in src.describe()] == [
        (c.name, c.width, c.height, c.serial) for c in CAMS]
    got = list(src)
    assert src.read() is None
    src.close()
    want = recorded_sets()
    assert len(got) == N_SETS and src.finished
    for g, w in zip(got, want):
        assert (g.sequence, g.capture_ns, g.cameras, g.skew_ns, g.missing) == (
            w.sequence, w.capture_ns, w.cameras, w.skew_ns, w.missing)
        for gf, wf in zip(g.frames, w.frames):
            if wf is None:
                assert gf is None
                continue
            assert (gf.camera, gf.capture_ns, gf.sequence) == (wf.camera, wf.capture_ns, wf.sequence)
            assert gf.image.shape == wf.image.shape and gf.image.dtype == np.uint8
            # MJPG at quality 95: a few grey levels at most, and clearly not a neighbour frame.
            assert np.abs(gf.image.astype(int) - wf.image).mean() < 2.0
            c = g.cameras.index(gf.camera)
            k = g.sequence
            other = image(c, k + 1 if k < N_SETS - 1 else k - 1, CAMS[c])
            assert np.abs(gf.image.astype(int) - other).mean() > 5.0
    assert got[5].missing == ("array0/cam1",)


def test_replay_real_timing(session: Path):
    src = ReplaySource(session, realtime=True)
    src.open()
    t = time.monotonic()
    n = sum(1 for _ in src)
    elapsed = time.monotonic() - t
    assert n == N_SETS
    # 11 intervals of 20 ms between the first and the last set.
    assert 0.20 <= elapsed < 1.5, elapsed     # upper bound loose: a busy 2-core box


def test_replay_timeout_speed_and_rebase(session: Path):
    clock = [0]
    slept = []

    def sleep(s: float) -> None:
        slept.append(s)
        clock[0] += int(s * 1e9)

    src = ReplaySource(session, realtime=True, speed=2.0, rebase=True,
                       clock=lambda: clock[0], sleep=sleep)
    src.open()
    first = src.read()
    assert first.capture_ns == 0 and slept == []      # rebased onto the clock at the first read
    assert src.read(timeout_s=0.001) is None          # next set is 10 ms away at 2x speed
    assert slept == [0.001]
    second = src.read(timeout_s=1.0)
    assert second.sequence == 1 and second.capture_ns == 20 * MS
    assert clock[0] == 10 * MS


def test_loop_keeps_time_and_index_increasing(session: Path):
    src = ReplaySource(session, realtime=False, loop=True)
    src.open()
    sets = [src.read() for _ in range(2 * N_SETS + 1)]
    assert [fs.sequence for fs in sets] == list(range(2 * N_SETS + 1))
    times = [fs.capture_ns for fs in sets]
    # A pass lasts the recording plus one frame period, so the second pass follows on.
    assert all(times[k + N_SETS] - times[k] == N_SETS * 20 * MS for k in range(N_SETS + 1))
    assert times[N_SETS] - times[N_SETS - 1] == 20 * MS
    assert not src.finished


def test_writer_refuses_wrong_image_and_existing_session(session: Path, tmp_path: Path):
    with pytest.raises(SourceError) as err:
        SessionWriter(session, CAMS).open()
    assert str(err.value) == f"session {session} already exists; choose a new directory or pass overwrite"
    with SessionWriter(tmp_path / "s2", CAMS) as w:
        bad = Frame("array0/cam2", np.zeros((120, 160, 3), np.uint8), T0, 0)
        with pytest.raises(SourceError) as err:
            w.write(make_frameset(0, [c.name for c in CAMS], [None, None, bad]))
        assert str(err.value) == (f"session {tmp_path / 's2'}: camera array0/cam2 image is "
                                  f"(120, 160, 3) uint8, expected (64, 96, 3) uint8")
        stray = Frame("cam9", np.zeros((64, 96, 3), np.uint8), T0, 0)
        with pytest.raises(SourceError, match=r"frame from camera 'cam9', which is not in the session"):
            w.write(make_frameset(0, ["cam9"], [stray]))
    assert camera_filename("array0/cam3") == "array0_cam3.mjpeg"


def test_replay_errors(session: Path, tmp_path: Path):
    with pytest.raises(SourceError) as err:
        ReplaySource(tmp_path / "nothing")
    assert str(err.value) == (f"{tmp_path / 'nothing'}: not a recorded session (no session.json "
                              f"or timestamps.csv); record one with `appliance record`")
    # Cut the last row of a complete session: video and timestamps disagree, which must not pass silently.
    ts = session / "timestamps.csv"
    lines = ts.read_text().splitlines(keepends=True)
    ts.write_text("".join(lines[:-1]))
    size = (session / "array0_cam2.mjpeg").stat().st_size
    last = int(lines[-1].split(",")[4])
    with pytest.raises(SourceError) as err:
        ReplaySource(session, realtime=False)
    assert str(err.value) == (f"{session / 'array0_cam2.mjpeg'}: has {size} bytes but timestamps.csv "
                              f"lists frames of camera array0/cam2 up to byte {last}")
    # A row past the end of its file in a complete session
    ts.write_text("".join(lines[:-1]) + lines[-1].replace(f",{last},", f",{size},"))
    with pytest.raises(SourceError) as err:
        load_recording(session)
    assert str(err.value).endswith(f"is past the end of array0_cam2.mjpeg ({size} bytes); the session is damaged")
    (session / "array0_cam0.mjpeg").unlink()
    with pytest.raises(SourceError, match=r": video of camera array0/cam0 is missing \(array0_cam0.mjpeg\)$"):
        load_recording(session)


def test_unfinished_session_is_marked(tmp_path: Path):
    w = SessionWriter(tmp_path / "s", CAMS[:1]).open()
    w.write(make_frameset(0, [CAMS[0].name], [recorded_sets()[0].frames[0]]))
    assert json.loads((tmp_path / "s" / "session.json").read_text())["complete"] is False
    w.close()
    assert json.loads((tmp_path / "s" / "session.json").read_text())["complete"] is True


def test_checkpoints_keep_session_json_true_as_it_goes(tmp_path: Path):
    """Every checkpoint_s the counts in session.json are those of the rows on disk; frames since the
    last checkpoint are not listed yet (a kill -9 loses them, nothing before)."""
    now = [0.0]
    w = SessionWriter(tmp_path / "s", CAMS, checkpoint_s=1.0, clock=lambda: now[0]).open()
    sets = recorded_sets()
    for k, fs in enumerate(sets[:8]):
        now[0] = k * 0.3            # a checkpoint at the write at 1.2 s (set 4); the next is due at 2.2 s
        w.write(fs)
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    assert (meta["complete"], meta["frame_sets"], [c["frames"] for c in meta["cameras"]]) == (False, 5, [5, 5, 5])
    assert meta["end_ns"] == sets[4].capture_ns
    assert len((tmp_path / "s" / "timestamps.csv").read_text().splitlines()) == 1 + 15
    rec = load_recording(tmp_path / "s")
    assert [i for i, _ in rec.sets] == list(range(5))
    assert not (tmp_path / "s" / "session.json.tmp").exists()
    w.close()
    assert json.loads((tmp_path / "s" / "session.json").read_text())["frame_sets"] == 8


def test_a_session_cut_short_replays_to_its_last_whole_frame(session: Path):
    """What a crash leaves: complete false, a half row at the end of timestamps.csv, a JPEG that
    did not reach the disk in full. The replay gives the sets up to there, no error."""
    meta = json.loads((session / "session.json").read_text())
    meta["complete"] = False
    (session / "session.json").write_text(json.dumps(meta))
    ts = session / "timestamps.csv"
    lines = ts.read_text().splitlines(keepends=True)
    # set 11's cam0 row is whole, but its JPEG is cut; set 11's cam2 row is half written
    cam0 = session / "array0_cam0.mjpeg"
    cam0.write_bytes(cam0.read_bytes()[:-100])
    ts.write_text("".join(lines[:-1]) + lines[-1][:9])
    src = ReplaySource(session, realtime=False)
    src.open()
    got = list(src)
    src.close()
    assert [fs.sequence for fs in got] == list(range(11))
    assert all(f.image is not None for fs in got for f in fs.frames if f is not None)


def test_version_1_sessions_with_avis_still_replay(tmp_path: Path):
    import cv2

    d = tmp_path / "v1"
    d.mkdir()
    info = CAMS[0]
    w = cv2.VideoWriter(str(d / "array0_cam0.avi"), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter.fourcc(*"MJPG"),
                        50.0, (info.width, info.height), [cv2.VIDEOWRITER_PROP_QUALITY, 95])
    rows = ["sync_index,camera,capture_ns,sequence\n"]
    for k in range(4):
        w.write(image(0, k, info))
        rows.append(f"{k},{info.name},{T0 + k * 20 * MS},{k}\n")
    w.release()
    (d / "timestamps.csv").write_text("".join(rows))
    (d / "session.json").write_text(json.dumps({
        "format": "easyvis-session", "version": 1, "fps": 50.0, "frame_sets": 4, "complete": True,
        "cameras": [{"name": info.name, "file": "array0_cam0.avi", "width": info.width, "height": info.height}]}))
    src = ReplaySource(d, realtime=False)
    src.open()
    got = list(src)
    src.close()
    assert [fs.sequence for fs in got] == [0, 1, 2, 3]
    assert np.abs(got[2].frames[0].image.astype(int) - image(0, 2, info)).mean() < 2.0


def caliscope_csv() -> dict[int, dict[int, float]]:
    out: dict[int, dict[int, float]] = {}
    with open(CALISCOPE / "timestamps.csv") as fh:
        for row in csv.DictReader(fh):
            out.setdefault(int(row["sync_index"]), {})[int(row["cam_id"])] = float(row["frame_time"])
    return out


def test_caliscope_recording_replays_by_sync_index():
    if not CALISCOPE.is_dir():
        pytest.skip(f"{CALISCOPE} not present")
    table = caliscope_csv()
    src = ReplaySource(CALISCOPE, realtime=False)
    src.open()
    info = src.describe()
    assert [(c.name, c.width, c.height) for c in info] == [(f"cam_{i}", 1280, 720) for i in range(4)]
    meter = SkewMeter([c.name for c in info], window=1000)
    sets = []
    previous = None
    for fs in src:
        meter.update(fs)
        sets.append(fs)
        assert [f.image.shape for f in fs.frames] == [(720, 1280, 3)] * 4
        if previous is not None:    # the videos advance: consecutive frames differ
            assert np.abs(fs.frames[0].image[::8, ::8].astype(int) - previous).mean() > 0.1
        previous = fs.frames[0].image[::8, ::8].astype(int)
    src.close()
    assert [fs.sequence for fs in sets] == sorted(table) == list(range(35, 92))
    expected_skew = {f"cam_{i}": [] for i in range(4)}
    for fs in sets:
        times = table[fs.sequence]
        assert [f.capture_ns for f in fs.frames] == [round(times[i] * 1e9) for i in range(4)]
        assert [f.sequence for f in fs.frames] == [fs.sequence - 35] * 4
        ref = np.median([round(times[i] * 1e9) for i in range(4)])
        for i in range(4):
            expected_skew[f"cam_{i}"].append(round(times[i] * 1e9) - ref)
        assert fs.skew_ns == tuple(int(round(times[i] * 1e9) - int(ref)) for i in range(4))
    med = meter.median_ns()
    for cam, values in expected_skew.items():
        assert abs(med[cam] - np.median(values)) <= 1, cam
    # This rig is imperfectly synced: some views sit more than 15 ms from their set.
    assert max(abs(s) for fs in sets for s in fs.skew_ns) > 15 * MS
    assert 5.9 < src.recording.fps < 6.1
