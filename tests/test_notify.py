"""appliance.service.notify against a real AF_UNIX datagram socket standing in for systemd."""
from __future__ import annotations

import logging
import os
import socket
from pathlib import Path

import pytest

from appliance.service.notify import Notifier, Watchdog


@pytest.fixture
def listener(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "notify.sock"
    if len(str(path)) > 100:        # sun_path is 108 bytes
        pytest.skip(f"tmp path too long for a unix socket: {path}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    yield sock
    sock.close()


def received(sock: socket.socket) -> bytes:
    return sock.recv(4096)


def test_state_changes_are_exact_datagrams(listener: socket.socket):
    n = Notifier()
    assert n.enabled
    assert n.ready("first frame set processed")
    assert received(listener) == b"READY=1\nSTATUS=first frame set processed"
    assert n.watchdog()
    assert received(listener) == b"WATCHDOG=1"
    assert n.status("5 views, 29.8 fps")
    assert received(listener) == b"STATUS=5 views, 29.8 fps"
    assert n.stopping()
    assert received(listener) == b"STOPPING=1"
    assert n.send("READY=1", STATUS="x", MAINPID=os.getpid())
    assert received(listener) == f"READY=1\nSTATUS=x\nMAINPID={os.getpid()}".encode()
    n.close()


def test_abstract_socket(monkeypatch: pytest.MonkeyPatch):
    name = f"easyvis-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    try:
        assert Notifier().ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_disabled_without_socket(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and n.ready() is False and n.watchdog() is False


def test_vanished_socket_warns_once_and_goes_on(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    n = Notifier(str(tmp_path / "gone.sock"))
    with caplog.at_level(logging.WARNING, logger="appliance.service.notify"):
        assert n.watchdog() is False
        assert n.watchdog() is False
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and warnings[0].startswith(f"sd_notify to {tmp_path / 'gone.sock'} failed: ")


def test_newline_in_a_field_is_refused(listener: socket.socket):
    with pytest.raises(ValueError, match=r"^sd_notify field 'STATUS=a\\nREADY=1' contains a newline$"):
        Notifier().status("a\nREADY=1")


def test_watchdog_pings_at_half_the_timeout(listener: socket.socket):
    env = {"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}
    wd = Watchdog(Notifier(), env=env)
    assert wd.enabled and wd.timeout_s == 10.0 and wd.interval_s == 5.0
    assert wd.due(now=100.0)
    assert wd.maybe_ping(now=100.0) is True
    assert received(listener) == b"WATCHDOG=1"
    assert not wd.due(now=104.9) and wd.maybe_ping(now=104.9) is False
    assert wd.due(now=105.0) and wd.maybe_ping(now=105.0) is True
    assert received(listener) == b"WATCHDOG=1"
    listener.settimeout(0.05)
    with pytest.raises(socket.timeout):
        received(listener)      # nothing more was sent


def test_watchdog_for_another_pid_or_unset_is_off(listener: socket.socket):
    assert not Watchdog(Notifier(), env={"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}).enabled
    assert not Watchdog(Notifier(), env={}).enabled
    assert not Watchdog(Notifier(), env={"WATCHDOG_USEC": "soon"}).enabled
    off = Watchdog(Notifier(), env={})
    assert off.due(now=0.0) is False and off.maybe_ping(now=0.0) is False
