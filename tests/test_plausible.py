"""Plausibility before anything is published: the box's working volume, a tool or bean from two
views held back, a new one confirmed over frame sets, a replay's times on the live clock; and
the real caliscope recording (a ChArUco board waved, no tool, no bean) through the daemon with
the shipped model: no tool and no bean published."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from appliance.config import load_config, parse_config
from appliance.reconstruct.plausible import WorkingVolume, working_volume
from appliance.reconstruct.reconstructor import Reconstructor
from appliance.reconstruct.track import Tracker
from appliance.skeleton import BEAN

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Det:
    cls: int
    keypoints: np.ndarray
    score: float = 0.9
    kpt_conf: np.ndarray = field(default_factory=lambda: np.ones(4))
    box: np.ndarray = field(default_factory=lambda: np.zeros(4))


def beans_seen(rig, points_mm, views) -> list[list[Det]]:
    """Bean detections of ``points_mm`` (N, 3) in ``views`` (indices), exact projections."""
    uv = rig.project(np.asarray(points_mm, float).reshape(-1, 3))      # (V, N, 2)
    return [[Det(BEAN, np.repeat(uv[v, n][None], 4, axis=0)) for n in range(uv.shape[1])]
            if v in views else [] for v in range(len(rig))]


def test_the_default_volume_holds_the_simulated_box_and_not_what_lies_metres_off():
    cfg = load_config(REPO / "config" / "box-5cam.toml")
    from appliance.pipeline.build import build_rig

    vol = working_volume(build_rig(cfg), cfg.reconstruct)
    from appliance.render.meshes import BOX_MM

    x, y, z = BOX_MM[0] / 2, BOX_MM[1] / 2, BOX_MM[2]
    for corner in [(sx * x, sy * y, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (0.0, z)]:
        assert vol.holds(np.array(corner)), corner
    assert vol.holds(np.array(cfg.reconstruct.ports))
    assert not vol.holds(np.array([7171.8, 11193.6, -1074.0]))      # a two-view "bean" of the real recording
    assert vol.holds(np.array([[0, 0, 10.0], [np.nan] * 3]))          # an unseen keypoint is no evidence
    set_ = parse_config({"reconstruct": {"working_volume_mm": [[100, 100, 100], [-100, -100, 0]]}})
    v = working_volume(build_rig(set_), set_.reconstruct)
    assert v.low_mm.tolist() == [-100, -100, 0] and v.high_mm.tolist() == [100, 100, 100]
    from appliance.errors import ConfigError

    with pytest.raises(ConfigError, match="two opposite corners"):
        parse_config({"reconstruct": {"working_volume_mm": [[0, 0, 0], [1, 1, 0]]}})


def test_nothing_outside_the_working_volume_is_reconstructed(rig5):
    cfg = load_config(REPO / "config" / "box-5cam.toml")
    rec = Reconstructor.from_config(rig5, cfg)
    c = rig5.centers.mean(axis=0)
    ahead = np.array([-5.0, 10.0, 0.0]) - c                  # the array's aim, then 3 m further
    far = c + 3000.0 * ahead / np.linalg.norm(ahead)
    assert (rig5.cameras[0].R @ far + rig5.cameras[0].t)[2] > 0      # in front of the cameras
    got = rec(beans_seen(rig5, [[20.0, 10.0, 8.0], far], views=range(5)))
    assert [b.position_mm.round().tolist() for b in got.beans] == [[20.0, 10.0, 8.0]]
    assert rec.implausible == 1
    assert len(Reconstructor(rig5)(beans_seen(rig5, [far], range(5))).beans) == 1   # no volume: there


def test_a_bean_from_two_views_is_held_back_and_a_new_one_confirmed_over_frame_sets(rig5):
    rec = Reconstructor(rig5)
    bean = [[30.0, -20.0, 8.0]]
    tr = Tracker(bean_birth_views=3, confirm_sets=3)
    two = rec(beans_seen(rig5, bean, views=[0, 1]))
    assert len(two.beans) == 1 and two.beans[0].used.sum() == 2
    assert [tr.update(two, k / 30).beans for k in range(5)] == [()] * 5   # never from two
    three = rec(beans_seen(rig5, bean, views=[0, 1, 2]))
    out = [tr.update(three, (5 + k) / 30).beans for k in range(4)]
    assert [len(b) for b in out] == [0, 0, 1, 1]                 # the third frame set in a row
    tid = out[2][0].track_id
    assert tid > 0 and [b.track_id for b in tr.update(two, 9 / 30).beans] == [tid]   # tracked: two do
    # a chance match: three views twice in a row, then two: never published, the id not spent
    tr2 = Tracker(bean_birth_views=3, confirm_sets=3)
    seen = [tr2.update(r, k / 30).beans for k, r in enumerate([three, three, two, three, three])]
    assert seen == [()] * 5
    assert [len(tr2.update(three, k / 30).beans) for k in (5, 6)] == [1, 1]
    assert tr2.update(three, 7 / 30).beans[0].track_id == 1
    assert len(Tracker().update(two, 0.0).beans) == 0           # bean_birth_views 3 by default
    assert len(Tracker(bean_birth_views=0).update(two, 0.0).beans) == 1


def test_a_replay_in_real_time_runs_on_the_live_clock(caliscope_dir):
    from appliance.pipeline.build import build_source

    cfg = _replay_config(caliscope_dir, port=7447)
    src, _ = build_source(cfg)
    src.open()
    try:
        fs = src.read(timeout_s=2.0)
        assert fs is not None and abs(fs.capture_ns - time.monotonic_ns()) < 2e9
    finally:
        src.close()
    fast, _ = build_source(cfg.model_copy(update={"source": cfg.source.model_copy(update={
        "replay": cfg.source.replay.model_copy(update={"realtime": False})})}))
    fast.open()
    try:                                        # as fast as it decodes: the recording's own times
        recorded = min(r.capture_ns for r in fast.recording.sets[0][1].values())
        assert abs(fast.read().capture_ns - recorded) < 1e8
    finally:
        fast.close()


def _replay_config(caliscope_dir: Path, port: int):
    return parse_config({
        "box": "calib",
        "source": {"type": "replay", "replay": {"path": str(caliscope_dir / "calibration" / "extrinsic")}},
        "calibration": {"file": str(caliscope_dir / "camera_array.toml")},
        "detector": {"model": str(REPO / "models" / "easyvis-pose.onnx")},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}})


@pytest.mark.slow
def test_the_real_recording_through_the_daemon_publishes_no_tool_and_no_bean(caliscope_dir, tmp_path):
    """The four-camera caliscope session and its own calibration, replayed at its rate through
    `appliance run` with the shipped model: the model finds beans and graspers on the board in
    every view, and before this their chance matches were published (1.4 beans a pose, some 7 m
    off). The stats' latency is the live one (it read 3 869 680 ms)."""
    from loopback import free_port, listening, wait_until

    from appliance.config.models import Zenoh
    from appliance.publish.publisher import open_session

    port = free_port()
    toml = tmp_path / "calib.toml"
    ext = caliscope_dir / "calibration" / "extrinsic"
    toml.write_text(f'box = "calib"\n[source]\ntype = "replay"\n[source.replay]\npath = "{ext}"\n'
                    f'[calibration]\nfile = "{caliscope_dir / "camera_array.toml"}"\n'
                    f'[detector]\nmodel = "{REPO / "models" / "easyvis-pose.onnx"}"\n'
                    f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n')
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "JOURNAL_STREAM")}
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "run", "--config", str(toml), "--quiet"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    poses, stats = [], []
    s = None
    try:
        assert wait_until(lambda: proc.poll() is not None or listening(port), 120)
        s = open_session(Zenoh(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
        s.declare_subscriber("easyvis/calib/pose", lambda x: poses.append(json.loads(x.payload.to_bytes())))
        s.declare_subscriber("easyvis/calib/stats", lambda x: stats.append(json.loads(x.payload.to_bytes())))
        proc.wait(timeout=180)                  # the daemon stops at the recording's end
    finally:
        if s is not None:
            s.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err[-3000:]
    assert len(poses) >= 30, (len(poses), err[-2000:])
    assert sum(len(p["beans"]) for p in poses) == 0, [p["beans"] for p in poses if p["beans"]]
    assert sum(len(p["tools"]) for p in poses) == 0, [p["tools"] for p in poses if p["tools"]]
    lat = [st["latency"]["median_ms"] for st in stats if st["latency"]["median_ms"] is not None]
    assert lat and max(lat) < 2000, lat                # the live clock's, not another boot's
    acq = [st["stages"]["acquire"]["median_ms"] for st in stats
           if (st.get("stages") or {}).get("acquire", {}).get("median_ms") is not None]
    assert acq and max(acq) < 2000, acq
