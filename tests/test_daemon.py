"""`appliance run` as systemd runs it: a real NOTIFY_SOCKET, watchdog, SIGTERM."""
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    assert r.returncode == 2
    assert r.stderr.strip() == f"appliance: error: {bad}: source.type: Input should be 'fake', 'v4l2' or 'replay'"
