"""drivers.v4l2 without a camera: error paths, timestamp conversion, back-off and reopen attempts."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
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
        V4L2Camera("cam0", str(fake), backend="opencv").open()
    assert str(err.value) == (f"camera cam0: OpenCV's V4L2 backend could not open {fake}; "
                              f"check it with `v4l2-ctl -d {fake} --all`")
    # The ioctl backend (the default): a plain file answers no V4L2 ioctl.
    cam = V4L2Camera("cam0", str(fake))
    with pytest.raises(SourceError) as err:
        cam.open()
    assert str(err.value) == (f"camera cam0: {fake} is not a V4L2 capture device (VIDIOC_QUERYCAP: "
                              f"Inappropriate ioctl for device); check it with `v4l2-ctl -d {fake} --all`")
    assert not cam.is_open and cam.grab() is False and cam.retrieve() is None
    with pytest.raises(SourceError, match="backend 'gst' is not one of ioctl, opencv"):
        V4L2Camera("cam0", str(fake), backend="gst")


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
    assert src.describe()[0].extra == {"fourcc": "MJPG", "open": False, "backend": "ioctl"}


def test_default_synchroniser_follows_the_mode():
    cams = [V4L2Camera("a", "/dev/x", fps=30), V4L2Camera("b", "/dev/y", fps=60)]
    soft = V4L2Source(cams).sync
    assert isinstance(soft, SoftwareSync) and soft.tolerance_ns == 16_666_666
    assert isinstance(V4L2Source(cams, trigger=object()).sync, HardwareSync)


class FakeCapture:
    """Stands in for cv2.VideoCapture on a V4L2 node: it delivers while the node exists (plugged in)
    and nothing once it is gone, as a UVC camera does when its cable is pulled."""

    opened: list[str] = []

    def __init__(self, node: str):
        self.node = Path(node)
        self.props: dict[int, float] = {}
        self.open = self.node.exists()
        FakeCapture.opened.append(str(node))

    def isOpened(self) -> bool:
        return self.open

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        import time
        if prop == cv2.CAP_PROP_POS_MSEC:
            return time.monotonic_ns() / 1e6
        return self.props.get(prop, 0.0)

    def grab(self) -> bool:
        import time
        time.sleep(0.01)
        return self.open and self.node.exists()

    def retrieve(self):
        h, w = int(self.props[cv2.CAP_PROP_FRAME_HEIGHT]), int(self.props[cv2.CAP_PROP_FRAME_WIDTH])
        return True, np.zeros((h, w, 3), np.uint8)

    def release(self) -> None:
        self.open = False


def test_a_camera_absent_at_start_is_found_when_plugged_in_and_again_after_a_replug(tmp_path: Path, caplog):
    """The array starts without cam1; it is plugged in as video7, pulled, and plugged in again as
    video9: each retry looks it up again by serial, so every node it comes back as is found."""
    from functools import partial

    from drivers import sysfs
    from test_drivers_sysfs import add_camera, unplug

    root, dev = tmp_path / "sys", tmp_path / "dev"
    dev.mkdir()

    def plug(n: int, port: str, serial: str) -> None:
        add_camera(root, n, port, serial)
        (dev / f"video{n}").write_bytes(b"")

    plug(0, "1-2.1", "EV0-CAM0")
    plug(4, "1-2.3", "EV0-CAM2")
    cams = [V4L2Camera(f"cam{i}", "", width=64, height=48, fps=30.0, capture=FakeCapture,
                       locate=partial(sysfs.locate, f"serial=EV0-CAM{i}", root, dev, slot=f"cam{i}"))
            for i in range(3)]
    src = V4L2Source(cams, wait_for_cameras=True, backoff_initial_s=0.05, backoff_max_s=0.2)
    with caplog.at_level("WARNING", logger="drivers.v4l2"):
        src.open()                                  # no error: the daemon goes on without cam1
    assert caplog.messages == [
        "camera cam1 missing at start, retrying with back-off: cam1: no V4L2 capture device with "
        "serial=EV0-CAM1 (found: video0 (1-2.1, serial EV0-CAM0, 0c45:6366), video4 (1-2.3, serial "
        "EV0-CAM2, 0c45:6366)); plug the camera in, or fix its identity in the config "
        "(see `udevadm info /dev/videoN`)"]
    assert list(src.missing()) == ["cam1"]

    def until(cond, timeout_s=3.0):
        import time
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            fs = src.read(timeout_s=0.5)
            if fs is not None and cond(fs):
                return fs
        raise AssertionError("timed out")

    assert until(lambda fs: fs.missing == ("cam1",)).cameras == ("cam0", "cam1", "cam2")
    attempts = cams[1].stats.reopen_attempts
    plug(7, "1-2.2", "EV0-CAM1")
    until(lambda fs: fs.missing == ())
    assert cams[1].device == str(dev / "video7") and src.missing() == {}
    assert cams[1].stats.reopen_attempts > attempts and cams[1].stats.reopened == 1
    unplug(root, 7)
    (dev / "video7").unlink()
    until(lambda fs: fs.missing == ("cam1",))
    assert cams[1].stats.lost == 1 and "cam1" in src.missing()
    plug(9, "1-2.2", "EV0-CAM1")
    until(lambda fs: fs.missing == ())
    assert cams[1].device == str(dev / "video9") and cams[1].stats.reopened == 2
    src.close()


def test_no_camera_at_all_is_waited_for_not_an_error():
    src = V4L2Source([V4L2Camera("cam0", "/dev/nonexistent0")], wait_for_cameras=True,
                     backoff_initial_s=0.01)
    src.open()
    assert src.read(timeout_s=0.1) is None
    assert src.missing() == {"cam0": "camera cam0: /dev/nonexistent0 does not exist; is the camera "
                                     "plugged in? (`ls -l /dev/easyvis /dev/video*`)"}


class FlakyTrigger:
    """A trigger whose array's USB side answers only from the n-th start on."""

    def __init__(self, fail: int):
        self.fail, self.starts, self.running = fail, 0, False

    def start(self):
        self.starts += 1
        if self.starts <= self.fail:
            raise SourceError("array left: trocar array 1d6b:0104 not found on USB")
        self.running = True

    def stop(self):
        self.running = False


def test_a_trigger_that_cannot_start_fails_open_or_is_retried(caplog):
    cams = [V4L2Camera("cam0", "/dev/nonexistent0")]
    strict = V4L2Source(cams, trigger=FlakyTrigger(fail=1), require_all=False, wait_for_cameras=False,
                        backoff_initial_s=0.01)
    strict._start_trigger(count=False)      # the cameras are not there; the trigger alone
    assert strict._trigger_error == "array left: trocar array 1d6b:0104 not found on USB"
    trig = FlakyTrigger(fail=3)
    waiting = V4L2Source(cams, trigger=trig, wait_for_cameras=True, backoff_initial_s=0.01)
    with caplog.at_level("INFO", logger="drivers.v4l2"):
        waiting.open()                          # the daemon goes on and tries again
        assert not trig.running
        waiting.read(timeout_s=0.3)
    assert trig.running and trig.starts == 4
    assert caplog.messages.count("hardware trigger not started, retrying with back-off: array left: "
                                 "trocar array 1d6b:0104 not found on USB") == 1
    assert "hardware trigger started after 3 attempt(s)" in caplog.messages
    waiting.close()
    assert not trig.running
    assert waiting.sync_counts() == {"cam0": {"driver_dropped": 0, "corrupt": 0, "late": 0,
                                              "out_of_tolerance": 0, "slips": 0}}
