"""The display gateway's pacing of orbit controls (at most ``control_rate_hz`` a box, the newest
move wins) and its own figures (:class:`Metrics`: frames sent, dropped, glass-to-glass times)."""
from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from dataclasses import dataclass, field

from appliance.display.hub import Hub
from appliance.display.orbit import DEFAULT_EYE_MM, DEFAULT_TARGET_MM, Orbit
from appliance.publish.schema import ControlMessage

log = logging.getLogger("appliance.display.server")


@dataclass
class Metrics:
    """The gateway's own figures: frames sent, dropped (newest-wins), and per drawn frame the
    times in ms: capture -> drawn (glass to glass), gateway receipt -> drawn, capture -> publish."""

    sent: int = 0
    dropped: int = 0
    acked: int = 0
    ack_lost: int = 0
    glass_ms: deque = field(default_factory=lambda: deque(maxlen=100_000))
    browser_ms: deque = field(default_factory=lambda: deque(maxlen=100_000))
    publish_ms: deque = field(default_factory=lambda: deque(maxlen=100_000))

    def reset(self) -> None:
        self.sent = self.dropped = self.acked = self.ack_lost = 0
        for d in (self.glass_ms, self.browser_ms, self.publish_ms):
            d.clear()


class Pacer:
    """Viewpoint moves per box, at most ``rate_hz`` sends a second; the newest waiting move goes
    at the next slot (a drag ends where it was let go). Orbits start from the config's viewpoints."""

    def __init__(self, hub: Hub, rate_hz: float, viewpoints: dict[str, Orbit]) -> None:
        self.hub = hub
        self.interval_s = 1.0 / rate_hz
        self.start = dict(viewpoints)
        self.orbits: dict[tuple[str, str], Orbit] = {}
        self._pending: dict[str, dict[str, Orbit]] = {}
        self._last: dict[str, float] = {}
        self._timers: dict[str, asyncio.TimerHandle] = {}
        self.sent = 0

    def orbit(self, box: str, view: str) -> Orbit:
        o = self.orbits.get((box, view)) or self.start.get(view)
        return o or Orbit.from_eye(DEFAULT_EYE_MM, DEFAULT_TARGET_MM)

    def move(self, box: str, view: str, orbit: Orbit) -> None:
        self.orbits[(box, view)] = orbit
        self._pending.setdefault(box, {})[view] = orbit
        self._schedule(box)

    def again(self, box: str) -> None:
        """The daemon of ``box`` came back: give it the viewpoints moved before it went."""
        for (b, view), o in self.orbits.items():
            if b == box:
                self._pending.setdefault(box, {})[view] = o
        if self._pending.get(box):
            self._schedule(box)

    def _schedule(self, box: str) -> None:
        if box in self._timers:
            return
        wait = self._last.get(box, -1e9) + self.interval_s - time.monotonic()
        if wait <= 0:
            self._flush(box)
        else:
            self._timers[box] = asyncio.get_running_loop().call_later(wait, self._flush, box)

    def _flush(self, box: str) -> None:
        self._timers.pop(box, None)
        self._last[box] = time.monotonic()
        for view, o in self._pending.pop(box, {}).items():
            try:
                self.hub.send_control(box, ControlMessage(name=view, eye=o.eye, target=o.target,
                                                          fov_deg=o.fov_deg))
                self.sent += 1
            except Exception as exc:          # a closed session, a Zenoh error: say it, go on
                log.warning("display: control for %s/%s not sent: %s", box, view, exc)
