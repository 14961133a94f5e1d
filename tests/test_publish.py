"""Publish over Zenoh: real sessions on loopback only (a free TCP port per test, scouting off)."""
from __future__ import annotations

import argparse
import io
import json
import statistics
import threading
import time

import cv2
import numpy as np
import pytest
import zenoh

from appliance.config.models import Zenoh
from appliance.errors import ConfigError
from appliance.publish.publisher import Publisher, open_session, zenoh_config
from appliance.publish.schema import (BeanPose, ControlMessage, FrameMeta, PoseMessage, StageStats, StatsMessage,
                              ToolPose)
from appliance.cli.tools import register_watch as register
from appliance.tools.watch import parse_control, same_host, watch
from loopback import free_port, wait_until as _wait_until


def wait_until(pred, timeout: float = 2.0) -> bool:
    return _wait_until(pred, timeout, step=0.005)


PREFIX = "easyvis-test"
BOX = "box7"
BASE = f"{PREFIX}/{BOX}"


@pytest.fixture
def zcfg() -> Zenoh:
    return fresh()


@pytest.fixture
def connect():
    """``connect(cfg)``: the display side, a client session to a running publisher's endpoint."""
    sessions: list[zenoh.Session] = []

    def _connect(cfg: Zenoh) -> zenoh.Session:
        sessions.append(open_session(Zenoh(mode="client", listen=[], connect=cfg.listen, prefix=PREFIX)))
        return sessions[-1]

    yield _connect
    for s in sessions:
        s.close()


def fresh() -> Zenoh:
    return Zenoh(mode="peer", listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[], prefix=PREFIX)


def jpeg_640x480() -> bytes:
    y, x = np.mgrid[0:480, 0:640]
    img = np.dstack([x * 255 // 639, y * 255 // 479, (x + y) % 256]).astype(np.uint8)
    cv2.circle(img, (320, 240), 80, (255, 255, 255), -1)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()


def frame_meta(seq: int) -> FrameMeta:
    return FrameMeta(seq=seq, capture_ns=time.monotonic_ns(), publish_ns=0, view="side",
                     width=640, height=480)


def pose(seq: int) -> PoseMessage:
    tool = ToolPose(track_id=3, keypoints_mm=[[1.0, 2.0, 3.0], [1.5, 2.0, 3.0], [0.0, 0.0, 40.0], None],
                    views_used=[["cam0", "cam1"], ["cam0", "cam2"], ["cam1", "cam2", "cam3"], []],
                    bpe_px=[1.2, 0.8, 2.5, None], shaft_direction=[0.0, 0.6, 0.8], jaw_angle_deg=21.5)
    bean = BeanPose(track_id=9, position_mm=[10.0, -5.0, 2.0], views_used=["cam0", "cam4"], bpe_px=0.7)
    return PoseMessage(box=BOX, seq=seq, capture_ns=time.monotonic_ns(), tools=[tool], beans=[bean],
                       bpe_px=1.4)


def stats_msg() -> StatsMessage:
    s = StageStats(median_ms=10.0, p99_ms=20.0)
    return StatsMessage(box=BOX, uptime_s=3.0, frames_in=90, frames_processed=88, frames_dropped=2,
                        deadline_misses=1, degrade_level=0, fps=29.5, latency=s,
                        stages={"detect": s}, bpe_px=1.1, views_missing={"cam3": 4})


def test_zenoh_config_is_explicit_with_scouting_off(zcfg):
    conf = zenoh_config(zcfg)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == zcfg.listen
    assert json.loads(conf.get_json("connect/endpoints")) == []
    assert json.loads(conf.get_json("mode")) == "peer"
    # the shipped default too
    assert json.loads(zenoh_config(Zenoh()).get_json("scouting/multicast/enabled")) is False
    # a client never listens
    conf = zenoh_config(Zenoh(mode="client", connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(conf.get_json("listen/endpoints")) == []


@pytest.mark.parametrize("endpoint", ["127.0.0.1:7447", "tcpx/127.0.0.1:7447", "tcp/127.0.0.1",
                                      "tcp/127.0.0.1:99999", "tcp/"])
def test_bad_endpoint_is_a_config_error(endpoint):
    with pytest.raises(ConfigError, match="zenoh.listen") as info:
        zenoh_config(Zenoh(listen=[endpoint]))
    assert endpoint in str(info.value) and "tcp/127.0.0.1:7447" in str(info.value)
    with pytest.raises(ConfigError, match="needs a router"):
        zenoh_config(Zenoh(mode="client", connect=[]))


def test_port_in_use_and_dead_router_are_config_errors(zcfg):
    with Publisher(zcfg, BOX):
        with pytest.raises(ConfigError, match="already listens"):
            Publisher(zcfg, BOX)
    dead = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(ConfigError, match="is `appliance run`"):
        open_session(Zenoh(mode="client", listen=[], connect=[dead]))


def test_view_and_pose_come_back_intact(zcfg, connect, capsys):
    got: list[tuple[int, zenoh.Sample]] = []
    jpeg = jpeg_640x480()
    with Publisher(zcfg, BOX) as pub:
        client = connect(zcfg)
        sub = client.declare_subscriber(f"{BASE}/**", lambda s: got.append((time.monotonic_ns(), s)))
        msg = pose(41)
        # the view publisher is declared on first use: wait until the pose publisher sees the subscriber
        assert wait_until(lambda: pub.displays() >= 1)
        assert pub.publish_view("side", jpeg, frame_meta(41))
        assert pub.publish_pose(msg)
        assert wait_until(lambda: len(got) >= 2)
        by_key = {str(s.key_expr): (rx, s) for rx, s in got}
        rx, view = by_key[f"{BASE}/view/side"]
        assert view.payload.to_bytes() == jpeg
        assert str(view.encoding).startswith("image/jpeg")
        meta = FrameMeta.model_validate_json(view.attachment.to_bytes())
        assert (meta.seq, meta.view, meta.width, meta.height) == (41, "side", 640, 480)
        assert meta.capture_ns <= meta.publish_ns <= rx
        assert view.timestamp is not None                       # the HLC stamp travels too
        _, ps = by_key[f"{BASE}/pose"]
        back = PoseMessage.model_validate_json(ps.payload.to_bytes())
        assert back == msg
        pmeta = FrameMeta.model_validate_json(ps.attachment.to_bytes())
        assert (pmeta.seq, pmeta.capture_ns, pmeta.view) == (41, msg.capture_ns, "pose")
        assert ps.priority == zenoh.Priority.INTERACTIVE_HIGH and ps.express

        # put -> receive latency of a 640x480 JPEG on loopback
        got.clear()
        for i in range(40):
            pub.publish_view("side", jpeg, frame_meta(100 + i))
            time.sleep(0.01)
        assert wait_until(lambda: len(got) >= 40)
        lat = [(rx - FrameMeta.model_validate_json(s.attachment.to_bytes()).publish_ns) / 1e6 for rx, s in got]
        with capsys.disabled():
            print(f"\n  640x480 JPEG ({len(jpeg)} B) put->receive on loopback: median "
                  f"{statistics.median(lat):.3f} ms, max {max(lat):.3f} ms over {len(lat)}")
        assert statistics.median(lat) < 20
        assert pub.counts["views"] == 41 and pub.counts["poses"] == 1
        sub.undeclare()


def test_status_queryable_answers(zcfg, connect):
    calls = []

    def status():
        calls.append(1)
        return stats_msg().model_dump()

    with Publisher(zcfg, BOX, status=status) as pub:
        client = connect(zcfg)
        replies = list(client.get(f"{BASE}/status", timeout=2))
        assert len(replies) == 1 and replies[0].ok is not None
        assert StatsMessage.model_validate_json(replies[0].ok.payload.to_bytes()) == stats_msg()
        assert calls and pub.counts["status_queries"] == 1
        assert pub.publish_stats(stats_msg())

    def broken():
        raise RuntimeError("stats not ready")

    zcfg = fresh()
    with Publisher(zcfg, BOX, status=broken) as pub:
        replies = list(connect(zcfg).get(f"{BASE}/status", timeout=2))
        assert replies[0].err is not None and "stats not ready" in replies[0].err.payload.to_string()
        assert pub.counts["status_errors"] == 1


def test_liveliness_token_visible_and_gone_on_close(zcfg, connect):
    events: list[zenoh.SampleKind] = []
    pub = Publisher(zcfg, BOX)
    client = connect(zcfg)
    sub = client.liveliness().declare_subscriber(f"{BASE}/alive", lambda s: events.append(s.kind),
                                                 history=True)
    assert wait_until(lambda: zenoh.SampleKind.PUT in events)
    # a get too (retried: just after connecting, a liveliness get can come back empty)
    assert wait_until(lambda: any(r.ok is not None
                                  for r in client.liveliness().get(f"{BASE}/alive", timeout=1)))
    pub.close()
    assert wait_until(lambda: zenoh.SampleKind.DELETE in events)
    pub.close()                                                  # idempotent
    assert pub.publish_pose(pose(1)) is False                    # after close: counted, not raised
    assert pub.publish_view("side", b"", frame_meta(1)) is False
    assert pub.counts["put_errors"] == 2 and pub.displays() == 0
    sub.undeclare()


def test_bad_control_is_counted_good_one_arrives(zcfg, connect, caplog):
    received: list[ControlMessage] = []
    with Publisher(zcfg, BOX, on_control=received.append) as pub:
        ctl = connect(zcfg).declare_publisher(f"{BASE}/control")
        assert wait_until(lambda: ctl.matching_status.matching)
        ctl.put(b"{not json")
        ctl.put(json.dumps({"name": "top", "eye": [0, 0, 300], "zoom": 2}))       # unknown field
        ctl.put(json.dumps({"name": "a/b", "eye": [0, 0, 300]}))                  # not a key chunk
        good = ControlMessage(name="top", eye=(0.0, -50.0, 300.0), target=(0.0, 0.0, 10.0))
        ctl.put(good.model_dump_json())
        assert wait_until(lambda: received)
        assert received == [good]
        assert pub.counts["controls_bad"] == 3 and pub.counts["controls"] == 1
        # one line for the three (a flood of them would be one line per 10 s, with a count)
        bad = [r.getMessage() for r in caplog.records if "bad control" in r.getMessage()]
        assert len(bad) == 1

    def raising(msg):
        raise RuntimeError("renderer busy")

    zcfg = fresh()
    with Publisher(zcfg, BOX, on_control=raising) as pub:
        ctl = connect(zcfg).declare_publisher(f"{BASE}/control")
        assert wait_until(lambda: ctl.matching_status.matching)
        ctl.put(good.model_dump_json())
        assert wait_until(lambda: pub.counts["control_errors"] == 1)
        assert pub.publish_pose(pose(1))                           # the session still works


def test_displays_counts_subscribers(zcfg, connect):
    with Publisher(zcfg, BOX) as pub:
        client = connect(zcfg)
        pub.publish_view("side", b"\xff\xd8\xff\xd9", frame_meta(0))
        assert pub.displays() == 0
        sub = client.declare_subscriber(f"{BASE}/view/*", lambda s: None)
        assert wait_until(lambda: pub.displays() == 1)
        t1 = client.liveliness().declare_token(f"{BASE}/display/one")
        t2 = client.liveliness().declare_token(f"{BASE}/display/two")
        assert wait_until(lambda: pub.displays() == 2)
        t1.undeclare(), t2.undeclare(), sub.undeclare()
        assert wait_until(lambda: pub.displays() == 0)


def test_stalled_subscriber_does_not_slow_publish(zcfg, connect, capsys):
    # 3000 x 21 kB = 64 MB: more than loopback's socket buffers (they grow to 32 MB here) and
    # Zenoh's queues hold, so the publisher's queue is full for the second half of the run.
    sleep_s, n = 0.2, 3000
    received = []
    stall = threading.Event()
    stall.set()

    def stalled(sample):
        received.append(1)
        if stall.is_set():
            time.sleep(sleep_s)

    jpeg = jpeg_640x480()
    with Publisher(zcfg, BOX) as pub:
        sub = connect(zcfg).declare_subscriber(f"{BASE}/**", stalled)
        assert wait_until(lambda: pub.displays() >= 1)
        times = []
        t0 = time.perf_counter()
        for i in range(n):
            t = time.perf_counter()
            pub.publish_view("side", jpeg, frame_meta(i))
            times.append(time.perf_counter() - t)
        total = time.perf_counter() - t0
        t = time.perf_counter()
        pub.publish_pose(pose(n))                                 # a pose still goes out at once
        pose_s = time.perf_counter() - t
        full = statistics.median(times[-1000:])                   # the queue is full by then
        times.sort()
        with capsys.disabled():
            print(f"\n  stalled subscriber ({sleep_s * 1e3:.0f} ms a sample): {n} publish_view of "
                  f"{len(jpeg)} B in {total * 1e3:.1f} ms (median {statistics.median(times) * 1e3:.3f} ms, "
                  f"last 1000 {full * 1e3:.3f} ms, "
                  f"p99 {times[int(0.99 * n)] * 1e3:.2f} ms, max {times[-1] * 1e3:.2f} ms), "
                  f"pose {pose_s * 1e3:.2f} ms; the subscriber got {len(received)} meanwhile "
                  f"(its total sleep would be {n * sleep_s:.0f} s)")
        assert len(received) < 10                                # it really was stalled
        stall.clear()                                            # let it drain what got through
        seen = [-1]

        def drained() -> bool:
            done, seen[0] = seen[0] == len(received), len(received)
            return done
        while not drained():
            time.sleep(0.2)
        with capsys.disabled():
            print(f"  after the stall ended it received {len(received)} of {n + 1}: "
                  f"{n + 1 - len(received)} dropped at the publisher")
        assert total < 1.5, "publishing waited for a stalled subscriber"
        assert statistics.median(times) < 1e-3 and pose_s < 0.1
        assert len(received) < n, "nothing was dropped: the subscriber was not stalled long enough"
        sub.undeclare()


def test_parse_control_and_same_host():
    msg = parse_control("top eye=0,-200,100 target=0,0,20 fov=50")
    assert msg == ControlMessage(name="top", eye=(0, -200, 100), target=(0, 0, 20), fov_deg=50)
    for bad in ("top eye=1,2", "top colour=red", "a/b eye=1,2,3", "top eye=1,2,3 fov=300"):
        with pytest.raises(ConfigError, match="--control"):
            parse_control(bad)
    assert same_host(["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447"])
    assert not same_host(["tcp/10.0.0.2:7447"])


def test_register_adds_watch():
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    args = p.parse_args(["watch", "--connect", "tcp/127.0.0.1:7447", "--duration", "2", "--status"])
    assert args.func.__name__ == "cmd_watch" and args.connect == ["tcp/127.0.0.1:7447"]


def test_watch_end_to_end(zcfg, tmp_path):
    controls: list[ControlMessage] = []
    stop = threading.Event()
    jpeg = jpeg_640x480()
    with Publisher(zcfg, BOX, status=lambda: stats_msg(), on_control=controls.append) as pub:
        def loop():
            seq = 0
            while not stop.is_set():
                pub.publish_view("side", jpeg, frame_meta(seq))
                pub.publish_pose(pose(seq))
                if seq % 10 == 0:
                    pub.publish_stats(stats_msg())
                seq += 1
                time.sleep(1 / 30)

        th = threading.Thread(target=loop)
        th.start()
        out = io.StringIO()
        try:
            stats = watch(zcfg.listen, PREFIX, BOX, duration=1.2, save=tmp_path, status=True,
                          control=parse_control("top eye=0,0,300"), out=out)
        finally:
            stop.set()
            th.join()
    text = out.getvalue()
    assert f"{BASE} is alive" in text and "loopback: meaningful" in text and "status of" in text
    assert controls and controls[0].name == "top"
    assert stats[f"{BASE}/view/side"].total >= 20 and stats[f"{BASE}/pose"].total >= 20
    assert stats[f"{BASE}/view/side"].all_cap_ms and f"{BASE}/stats" in stats
    saved = list((tmp_path / "side").glob("*.jpg"))
    assert len(saved) >= 20 and saved[0].read_bytes() == jpeg
