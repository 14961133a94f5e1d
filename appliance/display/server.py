"""The web side of ``appliance display``: static page, one WebSocket per browser, newest-wins.

Why aiohttp: one asyncio library that serves static files, WebSockets and TLS with no ASGI
server beside it (starlette needs uvicorn), so the gateway is one process, one loop and one
dependency tree; it is on PyPI for our Python and its WebSocket writer awaits the socket's
drain, which is what newest-wins needs.

Newest-wins, per browser and per view: the gateway holds one slot per view. A frame that
arrives while the slot is full replaces the one there (counted as dropped for that browser);
the slot is sent only once the browser has acknowledged drawing the frame before it. So a
slow screen gets fewer frames, never older ones, and no queue builds anywhere: not in the
gateway, not in the socket, not in the page.

The ack also times the page: it carries the browser's receipt-to-drawn time, and the gateway
puts the drawing at ``ack - (round trip - draw) / 2`` on its own monotonic clock, the clock
of the daemon's ``capture_ns`` on the same host. :class:`Metrics` keeps those samples.
"""
from __future__ import annotations

import asyncio
import ipaddress
import itertools
import json
import logging
import secrets
import ssl
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from appliance.config.display import Display
from appliance.config.models import Zenoh
from appliance.display.access import OPERATOR, VIEWER, Access
from appliance.display.hub import Frame, Hub
from appliance.display.orbit import DEFAULT_EYE_MM, DEFAULT_TARGET_MM, Orbit
from appliance.display.protocol import (Ack, Auth, Hello, Orbit as OrbitMsg, ProtocolError, Reset, Watch, Zoom,
                                        pack_frame, parse_client)
from appliance.display.session_feed import SessionFeed
from appliance.errors import ConfigError
from appliance.publish.schema import ControlMessage

log = logging.getLogger(__name__)

STATIC = Path(__file__).with_name("static")
HELLO_TIMEOUT_S = 5.0          # a connection that says nothing is closed
ACK_TIMEOUT_S = 1.0            # a frame not acknowledged by then is taken as lost (the view goes on)
POSE_INTERVAL_S = 0.1          # numbers a person reads: 10 updates a second is plenty
WS_MAX_BYTES = 16 * 1024       # aiohttp closes (1009) above this; protocol.MAX_MESSAGE_BYTES answers below it
RATE_PER_S, RATE_BURST = 300.0, 300.0   # browser messages (acks included: 5 views at 30 fps are 150/s)
ERRORS_PER_S = 10              # error replies a second; the rest are counted into the next one
AUTH_FAILURES = 5              # wrong tokens before the connection is closed
AUTH_DELAY_S = 0.5             # after each wrong token
CLOSE_UNAUTHORIZED = 4401
CLOSE_POLICY = 1008
_LOOPBACK_NAMES = ("localhost",)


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


class Gateway:
    """The hub, the pacer and the browsers; :meth:`app` is the aiohttp application."""

    def __init__(self, cfg: Display, zenoh_client: Zenoh, viewpoints: dict[str, Orbit], access: Access,
                 resolve=None) -> None:
        self.cfg = cfg
        self.access = access
        self.hub = Hub(zenoh_client, floor_z_mm=cfg.floor_z_mm, resolve=resolve)
        # the daemon refuses a source's controls beyond zenoh.control_rate_hz: stay under it
        self.control_rate_hz = min(cfg.control_rate_hz, zenoh_client.control_rate_hz)
        self.pacer = Pacer(self.hub, self.control_rate_hz, viewpoints)
        self.metrics = Metrics()
        self.clients: set[Client] = set()
        self.zid_tag = f"{secrets.token_hex(4)}-"     # display tokens of this gateway: <tag><client id>
        self.loopback_only = _is_loopback(cfg.host)
        self.hub.listeners.add(self)        # box changes reach the pacer too
        self.sessions = SessionFeed(self.hub)   # the trainee's running score, <p>/*/session

    # the gateway listens to the hub like a browser does: a box that comes back gets its viewpoints
    def on_frame(self, frame: Frame) -> None:
        pass

    def on_message(self, box: str, msg: dict) -> None:
        if msg["type"] == "boxes" and msg.get("changed") == box:
            st = self.hub.boxes.get(box)
            if st is not None and st.alive:
                self.pacer.again(box)

    def on_connected(self) -> None:
        pass

    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._headers], client_max_size=4096)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/healthz", self._health)
        app.router.add_static("/static/", STATIC, show_index=False, follow_symlinks=False)
        app.on_startup.append(self._on_startup)
        app.on_shutdown.append(self._on_shutdown)
        return app

    async def _on_startup(self, _app) -> None:
        self._start_task = asyncio.get_running_loop().create_task(self._start_hub())

    async def _start_hub(self) -> None:
        try:
            await self.hub.start()
        except Exception as exc:
            log.error("display: the Zenoh session did not open: %s", exc)

    async def _on_shutdown(self, _app) -> None:
        for c in list(self.clients):
            c.close()
            await c.ws.close(code=1001, message=b"the display gateway is stopping")
        self.hub.close()

    @web.middleware
    async def _headers(self, request: web.Request, handler):
        if self.loopback_only and not _loopback_host(request.host):
            # DNS rebinding: a web page elsewhere must not reach a loopback-only gateway by name
            return web.Response(status=421, text=f"this display answers only to 127.0.0.1 or localhost, "
                                                 f"not {request.host!r}\n")
        resp = await handler(request)
        resp.headers.setdefault("Cache-Control", "no-cache")
        resp.headers["X-Content-Type-Options"] = "nosniff"
        resp.headers["Referrer-Policy"] = "no-referrer"
        resp.headers["X-Frame-Options"] = "DENY"
        resp.headers["Content-Security-Policy"] = ("default-src 'self'; img-src 'self' blob: data:; "
                                                   "connect-src 'self'; style-src 'self'; script-src 'self'; "
                                                   "frame-ancestors 'none'")
        return resp

    async def _index(self, _request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _health(self, _request: web.Request) -> web.Response:
        body = {"zenoh": self.hub.connected, "browsers": len(self.clients), "sessions": self.sessions.counts,
                "boxes": {b.name: b.alive for b in self.hub.boxes.values()}}
        return web.json_response(body)

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin and urlsplit(origin).netloc != request.host:
            return web.Response(status=403, text=f"WebSocket from another site ({origin}) refused\n")
        if len(self.clients) >= self.cfg.max_clients:
            return web.Response(status=503, text=f"{self.cfg.max_clients} browsers are connected, "
                                                 f"the most display.max_clients allows\n")
        ws = web.WebSocketResponse(compress=False, max_msg_size=WS_MAX_BYTES, heartbeat=5.0)
        await ws.prepare(request)
        client = Client(self, ws, request.remote or "?")
        self.clients.add(client)
        sender = asyncio.get_running_loop().create_task(client.send_loop())
        try:
            await self._talk(client)
        except Exception:
            log.exception("display: connection %s from %s failed", client.id, client.remote)
        finally:
            client.close()
            self.clients.discard(client)
            self.hub.listeners.discard(client)
            sender.cancel()
            try:
                await sender
            except (asyncio.CancelledError, Exception):
                pass
            if not ws.closed:
                await ws.close()
        return ws

    async def _talk(self, client: Client) -> None:
        ws = client.ws
        try:
            first = await ws.receive(timeout=HELLO_TIMEOUT_S)
        except asyncio.TimeoutError:
            await ws.close(code=CLOSE_POLICY, message=b"no hello within 5 s")
            return
        if not await self._hello(client, first):
            return
        self.hub.listeners.add(client)
        async for msg in ws:
            if msg.type == WSMsgType.TEXT:
                if not client.allow():
                    client.error(f"too many messages: at most {RATE_PER_S:.0f} a second; this one is ignored")
                    continue
                try:
                    await self._handle(client, parse_client(msg.data))
                except ProtocolError as exc:
                    client.error(str(exc))
                except Exception as exc:            # ours, not the browser's: say so, no traceback out
                    log.exception("display: handling a message from %s", client.id)
                    client.error(f"the gateway failed on this message ({type(exc).__name__}); it is logged")
            elif msg.type == WSMsgType.BINARY:
                client.error("binary messages are not accepted: send JSON text")
            elif msg.type == WSMsgType.ERROR:
                log.info("display: %s: %s", client.id, ws.exception())
                break

    async def _hello(self, client: Client, first) -> bool:
        ws = client.ws

        async def refuse(text: str, code: int = CLOSE_POLICY) -> bool:
            await ws.send_str(json.dumps({"type": "error", "error": text, "about": "hello"}))
            await ws.close(code=code, message=text[:120].encode())
            return False

        if first.type != WSMsgType.TEXT:
            return await refuse("the first message must be a JSON hello: {\"type\": \"hello\", ...}")
        try:
            hello = parse_client(first.data)
        except ProtocolError as exc:
            return await refuse(f"hello: {exc}")
        if not isinstance(hello, Hello):
            return await refuse(f"the first message must be a hello, not {hello.type!r}")
        role = self.access.role(hello.token)
        if role is None:
            await asyncio.sleep(AUTH_DELAY_S)
            return await refuse("this display needs a viewer token: open the page with #token=... "
                                "at the end of its address", CLOSE_UNAUTHORIZED)
        client.role = role
        boxes = [b.summary() for b in self.hub.boxes.values()]
        await ws.send_str(json.dumps({"type": "hello", "role": role, "id": client.id, "boxes": boxes,
                                      "zenoh": self.hub.connected, "no_signal_ms": self.cfg.no_signal_ms,
                                      "operators": bool(self.access.operator_token)}))
        if hello.box is not None:
            client.watch(hello.box, hello.views)
        return True

    async def _handle(self, client: Client, msg) -> None:
        if isinstance(msg, Ack):
            client.ack(msg)
        elif isinstance(msg, Watch):
            client.watch(msg.box, msg.views)
        elif isinstance(msg, Hello):
            client.error("hello: already said; send watch to change box")
        elif isinstance(msg, Auth):
            if self.access.operator_token and self.access.role(msg.token) == OPERATOR:
                client.role = OPERATOR
                client.queue.append({"type": "role", "role": OPERATOR})
                client.wake.set()
                log.info("display: %s from %s is now operator", client.id, client.remote)
                return
            client.auth_failures += 1
            await asyncio.sleep(AUTH_DELAY_S)
            text = ("no operator token is set on this display: nobody may move the viewpoint"
                    if not self.access.operator_token else "wrong operator token")
            if client.auth_failures >= AUTH_FAILURES:
                await client.ws.send_str(json.dumps({"type": "error", "error": text, "about": "auth"}))
                await client.ws.close(code=CLOSE_UNAUTHORIZED, message=b"too many wrong tokens")
            else:
                client.error(text, "auth")
        else:
            self._move(client, msg)

    def _move(self, client: Client, msg: OrbitMsg | Zoom | Reset) -> None:
        if client.role != OPERATOR:
            client.error(f"{msg.type}: a {VIEWER} cannot move the viewpoint; the operator token lets you", msg.type)
            return
        st = self.hub.boxes.get(msg.box)
        if msg.box != client.box or st is None:
            client.error(f"{msg.type}: box {msg.box!r} is not the box this page watches ({client.box!r})", msg.type)
            return
        if msg.view not in st.views:
            client.error(f"{msg.type}: box {msg.box!r} has no view {msg.view!r} "
                         f"(it has {', '.join(sorted(st.views)) or 'none yet'})", msg.type)
            return
        o = self.pacer.orbit(msg.box, msg.view)
        if isinstance(msg, OrbitMsg):
            o = o.orbit(msg.d_azimuth_deg, msg.d_elevation_deg)
        elif isinstance(msg, Zoom):
            o = o.zoom(msg.factor)
        else:
            o = self.pacer.start.get(msg.view) or Orbit.from_eye(DEFAULT_EYE_MM, DEFAULT_TARGET_MM)
        self.pacer.move(msg.box, msg.view, o)
        note = {"type": "viewpoint", "box": msg.box, "view": msg.view, **o.as_dict()}
        for c in self.clients:
            if c.box == msg.box:
                c.texts[f"viewpoint:{msg.view}"] = note
                c.wake.set()


def _is_loopback(host: str) -> bool:
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _loopback_host(host_header: str) -> bool:
    name = urlsplit(f"//{host_header}").hostname or ""
    return _is_loopback(name)


def tls_context(cfg: Display, resolve) -> ssl.SSLContext | None:
    """The HTTPS context from display.tls_certificate / tls_private_key (None: plain HTTP)."""
    if not cfg.tls_certificate:
        return None
    cert, key = resolve(cfg.tls_certificate), resolve(cfg.tls_private_key)
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except FileNotFoundError as exc:
        raise ConfigError(f"display.tls_certificate / tls_private_key: {exc.filename or cert} does not "
                          f"exist; give the PEM files' paths") from None
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(f"display: the TLS certificate {cert} and key {key} do not load ({exc}); give a "
                          f"PEM certificate and its matching private key") from None
    return ctx
