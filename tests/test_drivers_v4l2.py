"""drivers.v4l2 without a camera: error paths, timestamp conversion, back-off and reopen attempts."""
from __future__ import annotations

from pathlib import Path

import pytest

from drivers.source import SourceError
from drivers.sync import HardwareSync, SoftwareSync
from drivers.v4l2 import Backoff, V4L2Camera, V4L2Source, buffer_time_to_monotonic_ns

S = 1_000_000_000


def test_missing_device_names_it():
    cam = V4L2Camera("array0/cam3", "/dev/easyvis/array0/cam3")
    with pytest.raises(SourceError) as err:
        cam.open()
    assert str(err.value) == ("camera array0/cam3: /dev/easyvis/array0/cam3 does not exist; is the "
                              "camera plugged in? (`ls -l /dev/easyvis /dev/video*`)")
    assert not cam.is_open and cam.grab() is False and cam.retrieve() is None


def test_a_file_that_is_not_a_camera(tmp_path: Path):
    fake = tmp_path / "video0"
    fake.write_bytes(b"")
    with pytest.raises(SourceError) as err:
        V4L2Camera("cam0", str(fake)).open()
    assert str(err.value) == (f"camera cam0: OpenCV's V4L2 backend could not open {fake}; "
                              f"check it with `v4l2-ctl -d {fake} --all`")


def test_bad_fourcc():
    with pytest.raises(SourceError) as err:
        V4L2Camera("cam0", "/dev/video0", fourcc="H264")
    assert str(err.value) == "camera cam0: fourcc 'H264' is not one of MJPG, YUYV"


def test_buffer_time_on_monotonic_clock():
    mono, real = 500 * S, 1_700_000_000 * S
    # 499.990 s of uptime as CAP_PROP_POS_MSEC (ms, microsecond resolution).
    assert buffer_time_to_monotonic_ns(499_990.123, mono, real) == 499_990_123_000
    assert buffer_time_to_monotonic_ns(500_000.0, mono, real) == mono


def test_buffer_time_on_realtime_clock_is_moved_to_monotonic():
    mono, real = 500 * S, 1_700_000_000 * S
    pos_ms = (real - 15_000_000) / 1e6           # stamped 15 ms ago on the wall clock
    assert buffer_time_to_monotonic_ns(pos_ms, mono, real) == mono - 15_000_000


@pytest.mark.parametrize("pos_ms", [0.0, -1.0, 500_001.0, 400_000.0, 1e15])
def test_unusable_buffer_times(pos_ms: float):
    # 0 = no timestamp; future; too old on both clocks; nonsense.
    assert buffer_time_to_monotonic_ns(pos_ms, 500 * S, 1_700_000_000 * S) is None


def test_backoff_doubles_to_a_cap_and_resets():
    b = Backoff(initial_s=0.5, max_s=3.0)
    waits = [b.failed(now_ns=0) for _ in range(5)]
    assert waits == [S // 2, S, 2 * S, 3 * S, 3 * S]
    assert b.failures == 5 and not b.due(2 * S) and b.due(3 * S)
    b.reset()
    assert b.due(0) and b.failed(10 * S) == S // 2


def test_source_open_fails_listing_every_missing_camera():
    src = V4L2Source([V4L2Camera("cam0", "/dev/nonexistent0"), V4L2Camera("cam1", "/dev/nonexistent1")])
    with pytest.raises(SourceError) as err:
        src.open()
    assert str(err.value).splitlines() == [
        "camera cam0: /dev/nonexistent0 does not exist; is the camera plugged in? (`ls -l /dev/easyvis /dev/video*`)",
        "camera cam1: /dev/nonexistent1 does not exist; is the camera plugged in? (`ls -l /dev/easyvis /dev/video*`)",
    ]
    # Even when partial operation is allowed, no camera at all is an error.
    with pytest.raises(SourceError):
        V4L2Source([V4L2Camera("cam0", "/dev/nonexistent0")], require_all=False).open()


def test_gone_cameras_are_retried_with_backoff():
    cams = [V4L2Camera("cam0", "/dev/nonexistent0")]
    src = V4L2Source(cams, require_all=False, backoff_initial_s=0.01, backoff_max_s=1.0)
    # Never opened: read() keeps trying on the back-off schedule and times out cleanly.
    assert src.read(timeout_s=0.2) is None
    stats = src.stats()["cam0"]
    # Attempts at about 0, 10, 30, 70, 150 ms: doubling, not spinning.
    assert 3 <= stats.reopen_attempts <= 6, stats.reopen_attempts
    assert stats.reopened == 0 and "/dev/nonexistent0 does not exist" in stats.last_error
    assert src.describe()[0].extra == {"fourcc": "MJPG", "open": False}


def test_default_synchroniser_follows_the_mode():
    cams = [V4L2Camera("a", "/dev/x", fps=30), V4L2Camera("b", "/dev/y", fps=60)]
    soft = V4L2Source(cams).sync
    assert isinstance(soft, SoftwareSync) and soft.tolerance_ns == 16_666_666
    assert isinstance(V4L2Source(cams, trigger=object()).sync, HardwareSync)
