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
import json
import logging
import secrets
import ssl
from pathlib import Path
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from appliance.config.display import Display
from appliance.config.models import Zenoh
from appliance.display.access import OPERATOR, VIEWER, Access
from appliance.display.hub import Frame, Hub
from appliance.display.orbit import DEFAULT_EYE_MM, DEFAULT_TARGET_MM, Orbit
from appliance.display.protocol import (Ack, Auth, Hello, Orbit as OrbitMsg, ProtocolError, Reset, Watch, Zoom,
                                        parse_client)
from appliance.display.client import RATE_PER_S, Client
from appliance.display.pacer import Metrics, Pacer
from appliance.display.session_feed import SessionFeed
from appliance.errors import ConfigError

log = logging.getLogger(__name__)

STATIC = Path(__file__).with_name("static")
HELLO_TIMEOUT_S = 5.0          # a connection that says nothing is closed
WS_MAX_BYTES = 16 * 1024       # aiohttp closes (1009) above this; protocol.MAX_MESSAGE_BYTES answers below it
AUTH_FAILURES = 5              # wrong tokens before the connection is closed
AUTH_DELAY_S = 0.5             # after each wrong token
CLOSE_UNAUTHORIZED = 4401
CLOSE_POLICY = 1008
_LOOPBACK_NAMES = ("localhost",)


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
