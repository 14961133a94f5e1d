"""The trainee's running score on the display: ``<p>/*/session`` in, a compact digest out.

The daemon puts a SessionMessage on ``<p>/<box>/session`` once per ``score.publish_interval_s``
while a session runs, at each event, and once more when it stops. Whoever reaches the Zenoh
network can put there too, so every sample is checked before a page sees any of it: the
SessionMessage model, then finite, bounded numbers (the model lets NaN through, and the
page's JSON.parse would refuse the whole message). A sample that fails is dropped, counted
(``counts["invalid"]``, in ``/healthz``) and logged at most once per ``LOG_EVERY_S``.

Off the video path: a sample is only parked on the loop (one slot per box, newest wins, an
overwritten one counted ``superseded``) and checked at most every ``CHECK_INTERVAL_S``; each
message is the whole state, so the newest is all a page needs. What goes to the browsers
is a few hundred bytes (no event list), through the same newest-wins text slot as the pose.
A box whose alive token goes has no session any more: the page says so.
"""
from __future__ import annotations

import asyncio
import logging
import math
import time

import zenoh
from pydantic import ValidationError

from appliance.display.hub import Hub
from appliance.publish.schema import SessionMessage

log = logging.getLogger(__name__)

MAX_SESSION_BYTES = 1 << 20     # a 30 min session with hundreds of events is ~100 kB
CHECK_INTERVAL_S = 0.2          # the daemon sends one a second (and at events): 5 a second is plenty
LOG_EVERY_S = 10.0
MAX_TOOLS = 8                   # a box has two graspers; a page line has room for a few
MAX_COUNT = 10**9
TEXT_CHARS, TOOL_CHARS = 64, 32


class SessionFeed:
    """Relays ``<p>/*/session`` to the hub's listeners as ``{"type": "session", ...}`` digests,
    and keeps each box's newest in ``BoxState.session`` for a page that opens later."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.counts = {"received": 0, "shown": 0, "invalid": 0, "superseded": 0}
        self._pending: dict[str, tuple[bytes, float]] = {}    # box -> (payload, rx wall time)
        self._timer: asyncio.TimerHandle | None = None
        self._last_check = 0.0
        self._logged = -math.inf
        hub.listeners.add(self)          # on_connected: subscribe; box changes: a dead box has no session

    # -- as a hub listener (on the loop) ---------------------------------------------------

    def on_connected(self) -> None:
        self.hub.subscribe(f"{self.hub.prefix}/*/session", self._on_sample)

    def on_frame(self, _frame) -> None:
        pass

    def on_message(self, box: str, msg: dict) -> None:
        if msg["type"] != "boxes" or msg.get("changed") != box:
            return
        st = self.hub.boxes.get(box)
        if st is not None and not st.alive and st.session is not None:
            st.session = None
            self.hub.broadcast(box, {"type": "session", "box": box, "state": "none"})

    # -- Zenoh samples (on the loop) --------------------------------------------------------

    def _on_sample(self, key, kind, payload, _att, _rx_ns, rx_wall) -> None:
        self.counts["received"] += 1
        box = self.hub.box_of(key, 2)
        if box is None or kind != zenoh.SampleKind.PUT or len(payload) > MAX_SESSION_BYTES:
            self._invalid(key, "not a put of at most 1 MiB on <p>/<box>/session")
            return
        if box in self._pending:
            self.counts["superseded"] += 1
        self._pending[box] = (payload, rx_wall)
        if self._timer is None:
            wait = max(0.0, self._last_check + CHECK_INTERVAL_S - time.monotonic())
            self._timer = asyncio.get_running_loop().call_later(wait, self._check)

    def _check(self) -> None:
        self._timer = None
        self._last_check = time.monotonic()
        pending, self._pending = self._pending, {}
        for box, (payload, rx_wall) in pending.items():
            try:
                digest = session_digest(SessionMessage.model_validate_json(payload))
            except ValidationError as exc:
                err = exc.errors()[0]
                self._invalid(f"{self.hub.prefix}/{box}/session",
                              f"{'.'.join(map(str, err['loc'])) or '(message)'}: {err['msg']}")
                continue
            except ValueError as exc:
                self._invalid(f"{self.hub.prefix}/{box}/session", str(exc))
                continue
            digest["box"] = box             # the key says which box, whatever the body claims
            digest["rx_wall"] = rx_wall
            self.hub.box(box).session = digest
            self.counts["shown"] += 1
            self.hub.broadcast(box, digest)

    def _invalid(self, key: str, why: str) -> None:
        self.counts["invalid"] += 1
        now = time.monotonic()
        if now - self._logged >= LOG_EVERY_S:
            self._logged = now
            log.warning("display: a session message on %s dropped (%d so far): %s", key,
                        self.counts["invalid"], why[:200])


def _finite(x: float | None, name: str, low: float = 0.0) -> float | None:
    if x is None:
        return None
    if not (math.isfinite(x) and low <= x < 1e12):
        raise ValueError(f"{name}: {x!r} is not a finite number of at least {low:g}")
    return round(x, 1)


def _count(n: int, name: str, low: int = 0) -> int:
    if not low <= n <= MAX_COUNT:
        raise ValueError(f"{name}: {n} is out of range")
    return n


def session_digest(msg: SessionMessage) -> dict:
    """A SessionMessage as the page's score panel: who, which task, how long, the beans, and
    per tool its path length (mm). ValueError: a number no daemon sends (NaN, inf, negative)."""
    tools = [{"tool": t.tool[:TOOL_CHARS], "path_length_mm": _finite(t.path_length_mm, f"{t.tool}.path_length_mm"),
              "placed": _count(t.placed, "placed"), "dropped": _count(t.dropped, "dropped")}
             for t in msg.tools[:MAX_TOOLS]]
    return {"type": "session", "box": msg.box, "state": msg.state, "session_id": msg.session_id[:100],
            "trainee": msg.trainee[:TEXT_CHARS], "task": msg.task[:TEXT_CHARS],
            "elapsed_s": _finite(msg.elapsed_s, "elapsed_s"),
            "beans_placed": _count(msg.beans_placed, "beans_placed", -MAX_COUNT),
            "placements": _count(msg.placements, "placements"), "drops": _count(msg.drops, "drops"),
            "lost": _count(msg.lost, "lost"), "tools": tools, "note": msg.note[:200]}
