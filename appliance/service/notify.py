"""Talking to systemd: sd_notify over $NOTIFY_SOCKET, and the watchdog's timing.

The protocol is one AF_UNIX datagram of newline-separated ``KEY=value`` lines
to the socket systemd names in $NOTIFY_SOCKET (a path, or ``@name`` for the
abstract namespace). Without $NOTIFY_SOCKET (not under systemd, or not
Type=notify) every call is a cheap no-op, so the daemon calls it regardless.
"""
from __future__ import annotations

import logging
import os
import socket
import time
from typing import Callable, Mapping

log = logging.getLogger(__name__)


def _address(value: str) -> str | bytes | None:
    if value.startswith("@"):
        return b"\0" + value[1:].encode()     # abstract socket: leading NUL, no file
    if value.startswith("/"):
        return value
    return None     # vsock: and other transports are not used by our unit


class Notifier:
    """Sends sd_notify messages; disabled (all sends return False) when there is no socket.

    socket_path: defaults to $NOTIFY_SOCKET of `env`.
    """

    def __init__(self, socket_path: str | None = None, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        raw = socket_path if socket_path is not None else env.get("NOTIFY_SOCKET", "")
        self.socket_path = raw
        self._address = _address(raw) if raw else None
        if raw and self._address is None:
            log.warning("NOTIFY_SOCKET=%s is not a path or @abstract name; not notifying", raw)
        self._sock: socket.socket | None = None
        self._warned = False

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def send(self, *lines: str, **fields: object) -> bool:
        """Send one datagram of lines (``"READY=1"``) and fields (``STATUS="..."``); True if sent."""
        if self._address is None:
            return False
        parts = list(lines) + [f"{k}={v}" for k, v in fields.items()]
        for p in parts:
            if "\n" in p:
                raise ValueError(f"sd_notify field {p!r} contains a newline")
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        try:
            self._sock.sendto("\n".join(parts).encode(), self._address)
            return True
        except OSError as e:
            # systemd gone or socket unreadable: the service goes on, the warning is said once.
            if not self._warned:
                log.warning("sd_notify to %s failed: %s", self.socket_path, e)
                self._warned = True
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.send("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class Watchdog:
    """When to send WATCHDOG=1: at half of WatchdogSec, as sd_watchdog_enabled(3) advises.

    usec: WatchdogSec in microseconds; defaults to $WATCHDOG_USEC, honoured only
      when $WATCHDOG_PID is unset or this process's pid. Disabled without it.
    clock: seconds, monotonic.
    The daemon calls ``maybe_ping()`` from its loop only after a frame set has
    been processed, so a stalled pipeline stops the pings and systemd restarts it.
    """

    def __init__(self, notifier: Notifier, usec: int | None = None,
                 env: Mapping[str, str] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        env = os.environ if env is None else env
        if usec is None:
            pid = env.get("WATCHDOG_PID", "")
            raw = env.get("WATCHDOG_USEC", "")
            usec = int(raw) if raw.isdigit() and (not pid or pid == str(os.getpid())) else 0
        self.notifier = notifier
        self.timeout_s = usec / 1e6
        self.interval_s = self.timeout_s / 2
        self.clock = clock
        self._last: float | None = None

    @property
    def enabled(self) -> bool:
        return self.timeout_s > 0 and self.notifier.enabled

    def due(self, now: float | None = None) -> bool:
        """True when a ping is owed (never pinged, or interval_s passed since the last)."""
        if not self.enabled:
            return False
        now = self.clock() if now is None else now
        return self._last is None or now - self._last >= self.interval_s

    def ping(self, now: float | None = None) -> bool:
        self._last = self.clock() if now is None else now
        return self.notifier.watchdog()

    def maybe_ping(self, now: float | None = None) -> bool:
        """Ping if due; True if a ping was sent."""
        now = self.clock() if now is None else now
        return self.ping(now) if self.due(now) else False
