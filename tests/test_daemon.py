"""`appliance run` as systemd runs it: a real NOTIFY_SOCKET, watchdog, SIGTERM."""
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from loopback import free_port as _port

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def config(tmp_path):
    p = tmp_path / "box.toml"
    p.write_text(f"""
[source.fake]
clip_frames = 20
fps = 20.0
[detector]
type = "oracle"
[zenoh]
listen = ["tcp/127.0.0.1:{_port()}"]
""")
    return p


def _messages(sock, until, deadline_s):
    got = []
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        sock.settimeout(max(0.05, end - time.monotonic()))
        try:
            got.append(sock.recv(4096).decode())
        except socket.timeout:
            break
        if until(got):
            break
    return got


def test_notify_protocol_and_clean_sigterm(tmp_path, config):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="2000000")
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "run", "--config", str(config), "--quiet"],
                            env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        got = _messages(sock, lambda g: any("READY=1" in m for m in g), 120)
        assert any(m.startswith("STATUS=starting") for m in got), got
        assert any("READY=1" in m for m in got), got
        got += _messages(sock, lambda g: sum("WATCHDOG=1" in m for m in g) >= 1, 5)
        got += _messages(sock, lambda g: any(m.startswith("STATUS=") and "frame sets/s" in m for m in g), 3)
        assert any("WATCHDOG=1" in m for m in got), got
        assert any(m.startswith("STATUS=") and "frame sets/s" in m for m in got), got
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        rest = _messages(sock, lambda g: any("STOPPING=1" in m for m in g), 2)
        assert any("STOPPING=1" in m for m in got + rest)
        assert proc.returncode == 0, err.decode()[-2000:]
        assert b"Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()


def test_bad_config_is_one_clear_line(tmp_path):
    bad = tmp_path / "box.toml"
    bad.write_text("[source]\ntype = 'usb'\n")
    r = subprocess.run([sys.executable, "-m", "appliance.cli", "run", "--config", str(bad)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 78       # EX_CONFIG: the unit does not restart on it (RestartPreventExitStatus=78)
    assert r.stderr.strip() == f"appliance: error: {bad}: source.type: Input should be 'fake', 'v4l2' or 'replay'"


class Listener:
    """A NOTIFY_SOCKET that keeps every datagram with the time it came, on a thread of its own."""

    def __init__(self, path: Path):
        import threading

        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.got: list[tuple[float, str]] = []
        self.done = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.done:
            try:
                self.got.append((time.monotonic(), self.sock.recv(4096).decode()))
            except socket.timeout:
                pass
            except OSError:
                return

    def wait(self, pred, timeout_s: float, after: float = 0.0) -> tuple[float, str]:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for at, m in list(self.got):
                if at >= after and pred(m):
                    return at, m
            time.sleep(0.05)
        raise AssertionError(f"no such message in {timeout_s} s: {[m for _, m in self.got[-8:]]}")

    def pings(self, start: float, end: float) -> list[float]:
        return [at for at, m in self.got if start <= at <= end and "WATCHDOG=1" in m.split("\n")]

    def close(self):
        self.done = True
        self.thread.join()
        self.sock.close()


def _daemon(tmp_path: Path, config: Path, watchdog_usec: int = 1_000_000):
    listener = Listener(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC=str(watchdog_usec))
    env.pop("WATCHDOG_PID", None)
    env.pop("JOURNAL_STREAM", None)
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "run", "--config", str(config), "--quiet"],
                            env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, listener


def _stop(proc, listener):
    try:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        return err
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()


def test_a_rig_of_other_cameras_exits_78_naming_it(tmp_path):
    from appliance.geometry.rig import Camera, Rig, save_rig
    from appliance.sim.rigs import sim_rig

    rig = tmp_path / "rig.toml"
    save_rig(Rig(Camera(f"cam{i}", c.size, c.K, c.dist, c.R, c.t) for i, c in enumerate(sim_rig(["left"]).cameras)),
             rig)
    cfg = tmp_path / "box.toml"
    cfg.write_text(f'[source.fake]\nclip_frames = 10\n[detector]\ntype = "oracle"\n[calibration]\nfile = "{rig}"\n')
    r = subprocess.run([sys.executable, "-m", "appliance.cli", "run", "--config", str(cfg), "--no-publish"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 78
    assert r.stderr == (f"appliance: error: calibration file {rig} names the cameras cam0, cam1, cam2, cam3, "
                        f"cam4; the source (source.type = \"fake\") has left0, left1, left2, left3, left4. "
                        f"The 3D would be wrong: set calibration.file to the calibration these cameras were "
                        f"taken with (a recorded session carries its own), or calibrate them with "
                        f"`appliance calibrate`\n")


@pytest.mark.slow
def test_v4l2_cameras_absent_at_start_the_daemon_waits_for_them(tmp_path):
    """No camera plugged in (an empty sysfs tree): not an exit like a config error, but a daemon that is
    ready, says which cameras are missing and why, feeds the watchdog and keeps looking."""
    sysfs = tmp_path / "sys"
    (sysfs / "class" / "video4linux").mkdir(parents=True)
    cams = "".join(f'[[source.v4l2.cameras]]\nname = "left{i}"\nserial = "EV0-CAM{i}"\n' for i in range(5))
    cfg = tmp_path / "box.toml"
    cfg.write_text(f'[source]\ntype = "v4l2"\n[source.v4l2]\nsysfs_root = "{sysfs}"\n{cams}'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{_port()}"]\n')
    proc, listener = _daemon(tmp_path, cfg)
    try:
        at, ready = listener.wait(lambda m: "READY=1" in m, 120)
        assert ready == ("READY=1\nSTATUS=NO VIEWS for 3 s: cameras left0, left1, left2, left3, left4 missing; "
                         "waiting for them (journal: why)"), ready
        time.sleep(3.0)
        assert proc.poll() is None
        assert len(listener.pings(at, at + 3.0)) >= 2        # alive and waiting: the watchdog is fed
    finally:
        err = _stop(proc, listener)
    assert proc.returncode == 0, err[-2000:]
    assert ("WARNING drivers.v4l2: camera left2 missing at start, retrying with back-off: left2: no V4L2 "
            "capture device with serial=EV0-CAM2 (found: none); plug the camera in, or fix its identity in "
            "the config (see `udevadm info /dev/videoN`) [camera=left2]") in err
    assert "Traceback" not in err


@pytest.mark.slow
def test_views_gone_and_back_and_a_stopped_loop_starves_the_watchdog(tmp_path):
    """The fake array's cameras all stop (a stalled_file names them) and come back: STATUS says NO VIEWS,
    the watchdog goes on being fed, the rate comes back. Then the daemon is frozen (SIGSTOP) for 3 s:
    no WATCHDOG=1 at all meanwhile, so systemd would restart it; after SIGCONT the pings come again."""
    stalled = tmp_path / "stalled"
    cfg = tmp_path / "box.toml"
    cfg.write_text(f'[source.fake]\nclip_frames = 20\nfps = 20.0\nstalled_file = "{stalled}"\n'
                   f'[detector]\ntype = "oracle"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{_port()}"]\n')
    proc, listener = _daemon(tmp_path, cfg)
    try:
        ready_at, _ = listener.wait(lambda m: "READY=1" in m, 120)
        stalled.write_text("".join(f"left{i}\n" for i in range(5)))
        gone_at = time.monotonic()
        at, status = listener.wait(lambda m: m.startswith("STATUS=NO VIEWS"), 5, after=gone_at)
        assert status.startswith("STATUS=NO VIEWS for ") and status.endswith(
            " s: cameras left0, left1, left2, left3, left4 missing; waiting for them (journal: why)")
        time.sleep(2.5)
        assert len(listener.pings(at, at + 2.5)) >= 2
        stalled.unlink()
        back_at = time.monotonic()
        listener.wait(lambda m: m.startswith("STATUS=") and "frame sets/s" in m and not m.startswith("STATUS=0.0"),
                      5, after=back_at)
        proc.send_signal(signal.SIGSTOP)
        stopped_at = time.monotonic()
        time.sleep(3.0)
        proc.send_signal(signal.SIGCONT)
        cont_at = time.monotonic()
        assert listener.pings(stopped_at + 0.1, cont_at) == []
        resumed, _ = listener.wait(lambda m: "WATCHDOG=1" in m.split("\n"), 5, after=cont_at)
        assert resumed - cont_at < 2.5
    finally:
        err = _stop(proc, listener)
    assert proc.returncode == 0, err[-2000:]
    assert "WARNING appliance.service.daemon: camera left0 missing from the frame sets [camera=left0]" in err
    assert "INFO appliance.service.daemon: camera left0 back in the frame sets [camera=left0]" in err
