"""One browser's WebSocket in the display gateway: its role, the box it watches, a newest-wins
slot per view and the frame in flight until the page acknowledges drawing it (server.py's
docstring has the why)."""
from __future__ import annotations

import asyncio
import itertools
import json
import time
from collections import deque
from typing import TYPE_CHECKING

from aiohttp import web

from appliance.display.hub import Frame
from appliance.display.protocol import Ack, pack_frame

if TYPE_CHECKING:
    from appliance.display.server import Gateway

ACK_TIMEOUT_S = 1.0            # a frame not acknowledged by then is taken as lost (the view goes on)
POSE_INTERVAL_S = 0.1          # numbers a person reads: 10 updates a second is plenty
RATE_PER_S, RATE_BURST = 300.0, 300.0   # browser messages (acks included: 5 views at 30 fps are 150/s)
ERRORS_PER_S = 10              # error replies a second; the rest are counted into the next one


class Client:
    """One browser's WebSocket: its role, the box it watches, its frame slots and what is in flight."""

    _ids = itertools.count(1)

    def __init__(self, gw: Gateway, ws: web.WebSocketResponse, remote: str) -> None:
        self.gw, self.ws, self.remote = gw, ws, remote
        self.id = f"web{next(self._ids)}"
        self.role: str | None = None
        self.box: str | None = None
        self.views: set[str] | None = None
        self.slots: dict[str, Frame] = {}
        self.in_flight: dict[str, tuple[int, int, Frame]] = {}     # view -> (frame id, send ns, frame)
        self.by_id: dict[int, str] = {}
        self.dropped: dict[str, int] = {}
        self.texts: dict[str, dict] = {}         # newest-wins per kind (pose, stats, views, boxes, ...)
        self.queue: deque[dict] = deque(maxlen=64)   # errors, role changes: each one said once
        self.wake = asyncio.Event()
        self.closed = False
        self.token = None
        self._frame_ids = itertools.count(1)
        self._last_pose = 0.0
        self._bucket, self._bucket_t = RATE_BURST, time.monotonic()
        self._errors_t, self._errors_n, self._errors_held = 0.0, 0, 0
        self.auth_failures = 0

    # -- from the hub (on the loop) ------------------------------------------------------

    def on_frame(self, frame: Frame) -> None:
        if frame.box != self.box or (self.views is not None and frame.view not in self.views):
            return
        if frame.view in self.slots:
            self.dropped[frame.view] = self.dropped.get(frame.view, 0) + 1
            self.gw.metrics.dropped += 1
        self.slots[frame.view] = frame
        self.wake.set()

    def on_message(self, box: str, msg: dict) -> None:
        if msg["type"] == "boxes":
            self.texts["boxes"] = msg
            if msg.get("changed") == self.box:
                st = self.gw.hub.boxes.get(box)
                self.texts["box"] = {"type": "box", "box": box, "alive": bool(st and st.alive),
                                     "since": st.since_wall if st else 0}
        elif box == self.box:
            self.texts[msg["type"]] = msg
        else:
            return
        self.wake.set()

    def on_connected(self) -> None:
        self.texts["link"] = {"type": "link", "zenoh": True}
        if self.box is not None and self.token is None:
            self.token = self.gw.hub.display_token(self.box, f"{self.gw.zid_tag}{self.id}")
        self.wake.set()

    # -- what the browser sends ------------------------------------------------------------

    def allow(self) -> bool:
        now = time.monotonic()
        self._bucket = min(RATE_BURST, self._bucket + (now - self._bucket_t) * RATE_PER_S)
        self._bucket_t = now
        if self._bucket < 1:
            return False
        self._bucket -= 1
        return True

    def error(self, text: str, about: str | None = None) -> None:
        now = time.monotonic()
        if now - self._errors_t >= 1.0:
            self._errors_t, self._errors_n = now, 0
        self._errors_n += 1
        if self._errors_n > ERRORS_PER_S:
            self._errors_held += 1
            return
        more = f" ({self._errors_held} more errors not shown)" if self._errors_held else ""
        self._errors_held = 0
        self.queue.append({"type": "error", "error": text + more, "about": about})
        self.wake.set()

    def watch(self, box: str, views: list[str] | None) -> None:
        if box != self.box:
            if self.box is not None:
                self.gw.hub.unwatch(self.box)
                self._undeclare()
            self.box = box
            self.gw.hub.watch(box)
            self.token = self.gw.hub.display_token(box, f"{self.gw.zid_tag}{self.id}")
        self.views = set(views) if views is not None else None
        self.slots.clear()
        self.in_flight.clear()
        self.by_id.clear()
        st = self.gw.hub.boxes.get(box)
        self.texts["box"] = {"type": "box", "box": box, "alive": bool(st and st.alive),
                             "since": st.since_wall if st else 0}
        if st is not None:
            self.texts["views"] = {"type": "views", "box": box, "views": sorted(st.views)}
            for kind in ("pose", "stats", "session"):
                msg = getattr(st, kind)
                if msg is not None:
                    self.texts[kind] = msg
        self.wake.set()

    def ack(self, msg: Ack) -> None:
        view = self.by_id.pop(msg.id, None)
        if view is None:
            return                    # late (taken as lost already) or made up: nothing to do
        fid, send_ns, frame = self.in_flight.pop(view)
        now = time.monotonic_ns()
        draw_ns = min(msg.draw_ms * 1e6, now - send_ns)
        drawn_ns = now - (now - send_ns - draw_ns) / 2
        m = self.gw.metrics
        m.acked += 1
        m.browser_ms.append((drawn_ns - frame.rx_ns) / 1e6)
        if frame.meta is not None:
            m.glass_ms.append((drawn_ns - frame.meta.capture_ns) / 1e6)
            m.publish_ms.append((frame.meta.publish_ns - frame.meta.capture_ns) / 1e6)
        self.wake.set()

    # -- the sender task ---------------------------------------------------------------

    async def send_loop(self) -> None:
        ws = self.ws
        while not self.closed and not ws.closed:
            try:
                await asyncio.wait_for(self.wake.wait(), timeout=POSE_INTERVAL_S)
            except asyncio.TimeoutError:
                pass
            self.wake.clear()
            while self.queue:
                await ws.send_str(json.dumps(self.queue.popleft()))
            now = time.monotonic()
            for kind in list(self.texts):
                if kind == "pose" and now - self._last_pose < POSE_INTERVAL_S:
                    continue
                msg = self.texts.pop(kind)
                if kind == "pose":
                    self._last_pose = now
                await ws.send_str(json.dumps(msg))
            now_ns = time.monotonic_ns()
            for view, (fid, send_ns, _) in list(self.in_flight.items()):
                if now_ns - send_ns > ACK_TIMEOUT_S * 1e9:
                    del self.in_flight[view]
                    self.by_id.pop(fid, None)
                    self.gw.metrics.ack_lost += 1
            for view in list(self.slots):
                if view in self.in_flight:
                    continue
                frame = self.slots.pop(view)
                fid = next(self._frame_ids)
                self.in_flight[view] = (fid, time.monotonic_ns(), frame)
                self.by_id[fid] = view
                head = {"id": fid, "box": frame.box, "view": view,
                        "seq": frame.meta.seq if frame.meta else -1,
                        "w": frame.meta.width if frame.meta else 0, "h": frame.meta.height if frame.meta else 0,
                        "dropped": self.dropped.get(view, 0), "rx_wall": frame.rx_wall}
                await ws.send_bytes(pack_frame(head, frame.jpeg))
                self.gw.metrics.sent += 1

    def _undeclare(self) -> None:
        if self.token is not None:
            try:
                self.token.undeclare()
            except Exception:
                pass
            self.token = None

    def close(self) -> None:
        self.closed = True
        self.wake.set()
        if self.box is not None:
            self.gw.hub.unwatch(self.box)
        self._undeclare()
