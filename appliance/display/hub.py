"""The gateway's Zenoh side: which boxes are alive, their newest frames, poses and stats.

One client session to the daemon's endpoints (or the room's router), scouting off. It
follows ``<p>/*/alive`` (liveliness, with history: boxes already running are seen at once),
``<p>/*/pose`` and ``<p>/*/stats`` always (and ``<p>/*/session``, through :mod:`.session_feed`),
and a box's ``<p>/<box>/view/*`` only while a browser watches that box. Every browser
watching a box declares ``<p>/<box>/display/<id>`` so the daemon (and ``appliance doctor``)
counts the screens.

Zenoh's callbacks run on its threads, one after another: they copy the sample and hand it
to the asyncio loop (``call_soon_threadsafe``), nothing more. The session retries its
endpoints every second, so the gateway may start before the daemon, and it comes back by
itself when the daemon restarts or the network returns.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh
from pydantic import ValidationError

from appliance.config.models import Zenoh
from appliance.display.protocol import pose_digest, stats_digest, valid_name
from appliance.publish.publisher import check_endpoint, zenoh_config
from appliance.publish.schema import ControlMessage, FrameMeta, PoseMessage, StatsMessage

log = logging.getLogger(__name__)

RETRY_MS = 1000            # reconnect period to the daemon (Zenoh's client default grows to 4 s)
MAX_JPEG_BYTES = 8 << 20   # a rendered view is ~50 kB; anything this large is not one


@dataclass(frozen=True)
class Frame:
    """One view's JPEG as received: ``rx_ns`` is this host's CLOCK_MONOTONIC."""

    box: str
    view: str
    jpeg: bytes
    meta: FrameMeta | None
    rx_ns: int
    rx_wall: float


@dataclass
class BoxState:
    """What is known of one box: alive or not (and since when), its views, the newest pose and stats."""

    name: str
    alive: bool = False
    since_wall: float = 0.0
    views: dict[str, float] = field(default_factory=dict)      # view -> wall time of its newest frame
    pose: dict | None = None
    stats: dict | None = None
    session: dict | None = None            # the newest training-session digest (session_feed.py)
    missing_total: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    bad: int = 0

    def summary(self) -> dict:
        return {"name": self.name, "alive": self.alive, "since": self.since_wall, "views": sorted(self.views)}


def client_of(z: Zenoh, endpoints: list[str]) -> Zenoh:
    """The daemon's ``[zenoh]`` (prefix, and whatever else it sets) as a client of ``endpoints``."""
    for ep in endpoints:
        check_endpoint(ep, "display.connect", listen=False)
    return z.model_copy(update={"mode": "client", "listen": [], "connect": list(endpoints)})


def session_config(z: Zenoh, resolve: Callable[[str], object] | None = None) -> zenoh.Config:
    """A client session: its open waits until an endpoint answers, and it reconnects every second.
    ``resolve``: the config's, for the relative paths of ``[zenoh.tls]`` / ``[zenoh.auth]``."""
    conf = zenoh_config(z, resolve)
    # A client's open fails at once when nobody answers (timeout 0); -1: open waits for the daemon.
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/retry", f'{{"period_init_ms": {RETRY_MS}, "period_max_ms": {RETRY_MS}, '
                                       f'"period_increase_factor": 1.0}}')
    return conf


def _settle(fut: asyncio.Future, result, exc) -> None:
    if fut.cancelled():
        if result is not None:
            result.close()
    elif exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(result)


class Hub:
    """Zenoh in, asyncio out. Listeners (the browsers' connections) are called on the loop:
    ``on_frame(frame)``, ``on_message(box, dict)`` for pose, stats and box changes."""

    def __init__(self, z: Zenoh, floor_z_mm: float = 0.0, resolve: Callable[[str], object] | None = None) -> None:
        """``z``: a client's ``[zenoh]`` (:func:`client_of`); ``resolve``: the config's."""
        self.prefix = z.prefix
        self.endpoints = list(z.connect)
        self.floor_z_mm = floor_z_mm
        self.boxes: dict[str, BoxState] = {}
        self.listeners: set = set()
        self.counts = {"frames": 0, "poses": 0, "stats": 0, "bad": 0, "controls": 0}
        self._conf = session_config(z, resolve)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: zenoh.Session | None = None
        self._subs: list = []
        self._view_subs: dict[str, tuple[int, object]] = {}   # box -> (watchers, subscriber)
        self._controls: dict[str, object] = {}
        self._closed = False

    # -- lifetime (on the loop) ----------------------------------------------------------

    async def start(self) -> None:
        """Open the session (waiting, off the loop, for the daemon to answer), then subscribe."""
        loop = self._loop = asyncio.get_running_loop()
        log.info("display: connecting to %s", ", ".join(self.endpoints))
        opened: asyncio.Future = loop.create_future()

        def open_() -> None:       # waits as long as the daemon is away: its own thread, left behind at exit
            result, error = None, None
            try:
                result = zenoh.open(self._conf)
            except Exception as exc:
                error = exc
            try:
                loop.call_soon_threadsafe(_settle, opened, result, error)
            except RuntimeError:        # the gateway stopped meanwhile
                if result is not None:
                    result.close()
        threading.Thread(target=open_, name="zenoh-open", daemon=True).start()
        s = await opened
        if self._closed:
            s.close()
            return
        self._session = s
        p = self.prefix
        self._subs = [
            s.liveliness().declare_subscriber(f"{p}/*/alive", self._zenoh_cb(self._on_alive), history=True),
            s.declare_subscriber(f"{p}/*/pose", self._zenoh_cb(self._on_pose)),
            s.declare_subscriber(f"{p}/*/stats", self._zenoh_cb(self._on_stats)),
        ]
        for box, (n, _) in list(self._view_subs.items()):
            self._view_subs[box] = (n, self._declare_views(box))
        for lst in list(self.listeners):
            lst.on_connected()
        log.info("display: Zenoh session open (%s)", s.zid())

    def close(self) -> None:
        self._closed = True
        if self._session is not None:
            self._session.close()
            self._session = None

    @property
    def connected(self) -> bool:
        return self._session is not None

    @property
    def session(self) -> zenoh.Session:
        assert self._session is not None, "the Zenoh session is not open yet"
        return self._session

    # -- what browsers ask for (on the loop) ---------------------------------------------

    def watch(self, box: str) -> None:
        """One more browser watches ``box``: receive its views."""
        n, sub = self._view_subs.get(box, (0, None))
        if sub is None and self.connected:
            sub = self._declare_views(box)
        self._view_subs[box] = (n + 1, sub)

    def _declare_views(self, box: str):
        return self.session.declare_subscriber(f"{self.prefix}/{box}/view/*", self._zenoh_cb(self._on_view))

    def unwatch(self, box: str) -> None:
        n, sub = self._view_subs.get(box, (0, None))
        if n <= 1:
            self._view_subs.pop(box, None)
            if sub is not None and self._session is not None:
                sub.undeclare()
        else:
            self._view_subs[box] = (n - 1, sub)

    def display_token(self, box: str, client_id: str):
        """Declare this browser as a display of ``box`` (the daemon counts them); undeclare it to
        leave. None while the session is not open."""
        if not self.connected:
            return None
        return self.session.liveliness().declare_token(f"{self.prefix}/{box}/display/{client_id}")

    def send_control(self, box: str, msg: ControlMessage) -> None:
        """Put one (already validated and rate-limited) ControlMessage on ``<p>/<box>/control``."""
        pub = self._controls.get(box)
        if pub is None:
            # DROP with express at the highest interactive priority: a stalled link must not stall
            # the web server; the next move (or the gateway's trailing send) supersedes a lost one.
            pub = self._controls[box] = self.session.declare_publisher(
                f"{self.prefix}/{box}/control", encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
        pub.put(msg.model_dump_json())
        self.counts["controls"] += 1

    def subscribe(self, key: str, handler: Callable) -> None:
        """One more subscriber on the open session; ``handler(key, kind, payload, attachment, rx_ns,
        rx_wall)`` runs on the loop, as the hub's own do (for :mod:`.session_feed`)."""
        self._subs.append(self.session.declare_subscriber(key, self._zenoh_cb(handler)))

    def box(self, name: str) -> BoxState:
        if name not in self.boxes:
            self.boxes[name] = BoxState(name)
        return self.boxes[name]

    # -- Zenoh threads -> loop ------------------------------------------------------------

    def _zenoh_cb(self, handler: Callable) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            item = (key, sample.kind, sample.payload.to_bytes(), att, time.monotonic_ns(), time.time())
            loop = self._loop
            if loop is not None and not loop.is_closed():
                try:
                    loop.call_soon_threadsafe(handler, *item)
                except RuntimeError:      # the loop closed between the check and the call
                    pass
        return cb

    def box_of(self, key: str, depth: int) -> str | None:
        """The box a ``depth``-chunk key under the prefix names; None (counted bad) if it is no name."""
        parts = key[len(self.prefix) + 1:].split("/")
        if len(parts) != depth or not valid_name(parts[0]):
            self.counts["bad"] += 1
            return None
        return parts[0]

    def _on_alive(self, key, kind, _payload, _att, _rx_ns, rx_wall) -> None:
        name = self.box_of(key, 2)
        if name is None:
            return
        st = self.box(name)
        alive = kind == zenoh.SampleKind.PUT
        if alive != st.alive or not st.since_wall:
            st.alive, st.since_wall = alive, rx_wall
            log.info("box %s %s", name, "is alive" if alive else "went away (alive token gone)")
            self.broadcast(name, {"type": "boxes", "boxes": [b.summary() for b in self.boxes.values()],
                                  "changed": name})

    def _on_view(self, key, kind, payload, att, rx_ns, rx_wall) -> None:
        parts = key[len(self.prefix) + 1:].split("/")
        if (kind != zenoh.SampleKind.PUT or len(parts) != 3 or not valid_name(parts[0])
                or not valid_name(parts[2]) or len(payload) > MAX_JPEG_BYTES
                or payload[:2] != b"\xff\xd8"):
            self.counts["bad"] += 1
            return
        meta = None
        if att is not None:
            try:
                meta = FrameMeta.model_validate_json(att)
            except ValidationError:
                pass
        box, view = parts[0], parts[2]
        st = self.box(box)
        new_view = view not in st.views
        st.views[view] = rx_wall
        st.frames += 1
        self.counts["frames"] += 1
        if new_view:
            self.broadcast(box, {"type": "views", "box": box, "views": sorted(st.views)})
        frame = Frame(box, view, payload, meta, rx_ns, rx_wall)
        for lst in list(self.listeners):
            lst.on_frame(frame)

    def _on_pose(self, key, kind, payload, _att, _rx_ns, rx_wall) -> None:
        box = self.box_of(key, 2)
        if box is None or kind != zenoh.SampleKind.PUT:
            return
        try:
            digest = pose_digest(PoseMessage.model_validate_json(payload), self.floor_z_mm)
        except (ValidationError, ValueError):
            self.counts["bad"] += 1
            return
        digest["box"] = box          # the key says which box, whatever the body claims
        digest["rx_wall"] = rx_wall
        self.box(box).pose = digest
        self.counts["poses"] += 1
        self.broadcast(box, digest)

    def _on_stats(self, key, kind, payload, _att, _rx_ns, rx_wall) -> None:
        box = self.box_of(key, 2)
        if box is None or kind != zenoh.SampleKind.PUT:
            return
        try:
            msg = StatsMessage.model_validate_json(payload)
        except ValidationError:
            self.counts["bad"] += 1
            return
        st = self.box(box)
        before = st.missing_total
        # a restarted daemon counts from 0 again: a smaller count is a new start, not a negative miss
        now = {k: (v - before.get(k, 0) if v >= before.get(k, 0) else v) for k, v in msg.views_missing.items()}
        st.missing_total = dict(msg.views_missing)
        digest = stats_digest(msg, now if before else {})
        digest["box"] = box
        digest["rx_wall"] = rx_wall
        st.stats = digest
        self.counts["stats"] += 1
        self.broadcast(box, digest)

    def broadcast(self, box: str, msg: dict) -> None:
        """``msg`` to every listener, on the loop."""
        for lst in list(self.listeners):
            lst.on_message(box, msg)
