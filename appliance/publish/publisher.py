"""Publishing over Zenoh: rendered views, poses, stats, a status queryable, a
liveliness token, and the control key through which a display moves a viewpoint.

The key space is documented in :mod:`appliance.publish.schema`; one key is added here:
``<p>/<box>/display/<id>`` is a liveliness token each display (``appliance
watch``) declares so that :meth:`Publisher.displays` can count them.

Quality of service, chosen so that a slow or stalled display can never slow the
loop:

- views: congestion control DROP at priority DATA. Frames are superseded 30
  times a second; losing one is better than waiting for it.
- pose: express (sent at once, not batched), priority INTERACTIVE_HIGH (its own
  transmission queue, served before the view queue, so a backlog of frames
  does not delay it) and also DROP. BLOCK is not used: on a stalled link a
  BLOCK put waits up to ``wait_before_close`` (5 s by default) and then closes
  the link, far past a 33 ms budget; a dropped pose is superseded by the next
  one a frame later.
- stats: DROP at DATA_HIGH.
- When a transmission queue is full, a DROP put waits at most
  ``DROP_WAIT_US`` (``DROP_WAIT_FRAGMENTS_US`` for a message split in
  fragments, larger than a 64 KiB batch) before dropping; both are set
  explicitly in :func:`zenoh_config` so the bound on a put is ours, not a
  library default. Zenoh does not tell the publisher about a drop: a receiver
  sees it as a gap in ``seq`` (``appliance watch`` counts them).

Every sample carries a Zenoh (HLC, wall-clock) timestamp; view and pose
samples also carry a :class:`~appliance.publish.schema.FrameMeta` attachment with the
monotonic capture and publish times (pose samples: ``view="pose"``,
``width = height = 0``).

Callbacks (``status``, ``on_control``) run on a Zenoh thread: keep them short
and thread-safe (e.g. copy a stats snapshot; put a control message on a queue).
Control samples pass :class:`~appliance.publish.control.ControlGate` first (rate,
schema, counting); ``on_control`` may refuse one by raising ControlRefused.

TLS, user/password and access control come from ``[zenoh]`` through
:mod:`appliance.publish.security`, which also checks at start what Zenoh would
otherwise get wrong silently.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from typing import Callable

import zenoh
from pydantic import ValidationError

from appliance.config.models import Zenoh
from appliance.errors import ConfigError
from appliance.logs import fields
from appliance.publish import security
from appliance.publish.control import ControlGate, short_error
from appliance.publish.schema import ControlMessage, FrameMeta, PoseMessage, SessionControl, SessionMessage, StatsMessage

log = logging.getLogger(__name__)

SESSION_CONTROL_MAX_BYTES = 4096   # a session control is a hundred bytes

DROP_WAIT_US = 1_000               # a DROP put waits at most this for room in a full queue
DROP_WAIT_FRAGMENTS_US = 5_000     # ... per fragmented message (library default: 50 ms)

_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
_BAD_KEY_CHARS = set("*$#?") | {" "}


def check_endpoint(endpoint: str, where: str, *, listen: bool) -> None:
    """Raise ConfigError unless ``endpoint`` looks like ``<protocol>/<address>``."""
    proto, sep, addr = endpoint.partition("/")
    example = "e.g. tcp/127.0.0.1:7447"
    if not sep or not addr:
        raise ConfigError(f"{where}: endpoint {endpoint!r} is not of the form "
                          f"<protocol>/<address> ({example})")
    if proto not in _PROTOCOLS:
        raise ConfigError(f"{where}: endpoint {endpoint!r} has unknown protocol {proto!r}; "
                          f"use one of {', '.join(_PROTOCOLS)} ({example})")
    if proto in _HOST_PORT:
        host_port = addr.split("?", 1)[0].split("#", 1)[0]
        host, colon, port = host_port.rpartition(":")
        low = 0 if listen else 1          # port 0 = any free port, only when listening
        if not colon or not host or not port.isdigit() or not low <= int(port) <= 65535:
            raise ConfigError(f"{where}: endpoint {endpoint!r} needs host:port with a port "
                              f"{low}-65535 ({example}; IPv6: tcp/[::1]:7447)")


def zenoh_config(cfg: Zenoh, resolve: Callable[[str], object] | None = None,
                 base: str | None = None) -> zenoh.Config:
    """The Zenoh session config for ``cfg``: explicit endpoints, scouting off unless enabled.

    Never the library default, which joins multicast 224.0.0.224:7446 and
    listens on every interface. ``multicast_scouting`` turns on both multicast
    and gossip scouting. A client cannot listen, so ``listen`` is ignored in
    client mode. ``resolve`` turns a relative path of ``[zenoh.tls]`` /
    ``[zenoh.auth]`` into one (the config's ``resolve``); ``base`` is the box's
    ``<prefix>/<box>``, which ``zenoh.acl`` needs.
    """
    listen = [] if cfg.mode == "client" else list(cfg.listen)
    for ep in listen:
        check_endpoint(ep, "zenoh.listen", listen=True)
    for ep in cfg.connect:
        check_endpoint(ep, "zenoh.connect", listen=False)
    if cfg.mode == "client" and not cfg.connect and not cfg.multicast_scouting:
        raise ConfigError("zenoh: mode 'client' needs a router or peer to connect to: set zenoh.connect "
                          "(e.g. [\"tcp/192.168.1.2:7447\"]) or multicast_scouting = true")
    if not listen and not cfg.connect and not cfg.multicast_scouting:
        raise ConfigError("zenoh: no listen or connect endpoint and scouting off: no display could "
                          "reach this session; set zenoh.listen (e.g. [\"tcp/127.0.0.1:7447\"])")
    scouting = bool(cfg.multicast_scouting)
    doc = {
        "mode": cfg.mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": list(cfg.connect)},
        "scouting": {"multicast": {"enabled": scouting}, "gossip": {"enabled": scouting}},
        "transport": {"link": {"tx": {"queue": {"congestion_control": {"drop": {
            "wait_before_drop": DROP_WAIT_US,
            "max_wait_before_drop_fragments": DROP_WAIT_FRAGMENTS_US}}}}},
            # The shared-memory transport maps a 32 MB pool per session for zero-copy to
            # same-host peers; our samples are <100 kB JPEGs and the displays are other machines.
            "shared_memory": {"enabled": False}},
    }
    security.apply(doc, cfg, resolve, base)
    try:
        return zenoh.Config.from_json5(json.dumps(doc))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh: {_zmsg(exc)} (listen {listen}, connect {list(cfg.connect)}); "
                          f"fix [zenoh] in the config") from None


def daemon_endpoints(cfg: Zenoh, fix: str = "give --connect tcp/HOST:7447") -> list[str]:
    """Where a client of this config (watch, display) reaches the daemon: its listen endpoints
    (wildcard hosts as loopback), else the router it connects to; ``fix`` ends the error."""
    if cfg.mode == "peer" and cfg.listen:
        return [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for ep in cfg.listen]
    if cfg.connect:
        return list(cfg.connect)
    raise ConfigError(f"zenoh: the config names no endpoint to reach the daemon: {fix}")


def open_session(cfg: Zenoh, resolve: Callable[[str], object] | None = None,
                 base: str | None = None) -> zenoh.Session:
    """``zenoh.open(zenoh_config(cfg))``, with a ConfigError that says what to fix."""
    conf = zenoh_config(cfg, resolve, base)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        msg = _zmsg(exc)
        tls_hint = security.open_error_hint(msg, cfg)
        if tls_hint and "Unable to connect" in msg:
            # a client is told only that much: ask the listener ourselves why it refuses
            reasons = [r for ep in cfg.connect if (r := security.probe_tls(ep, cfg, resolve))]
            if reasons:
                tls_hint = reasons[0]
            elif cfg.auth.user and all(security.is_tls(ep) for ep in cfg.connect):
                tls_hint = ("the TLS handshake passes, so the listener refused the user name or "
                            "password: check zenoh.auth.user and zenoh.auth.password_file "
                            "(appliance watch: --user, --password-file)")
        if tls_hint:
            hint = tls_hint
        elif "already in use" in msg:
            hint = ("another appliance (or zenohd) already listens there: stop it or choose another "
                    "port in zenoh.listen")
        elif "Unable to connect" in msg:
            hint = ("nothing answers there: is `appliance run` (or the router) running? "
                    "check zenoh.connect / --connect")
        else:
            hint = "check the endpoints in [zenoh]"
        raise ConfigError(f"zenoh: cannot open a session (listen {list(cfg.listen) if cfg.mode == 'peer' else []}, "
                          f"connect {list(cfg.connect)}): {msg}; {hint}") from None


def _zmsg(exc: Exception) -> str:
    """A ZError's message without the Rust source location."""
    text = str(exc).strip()
    text = text.split(" on: TransportLinkUnicast", 1)[0]      # a page of link internals follows
    return text.split(" at /", 1)[0].strip() if " at /" in text else text


def check_key_part(value: str, what: str) -> str:
    """A box name or prefix is part of every key: no wildcards, no empty chunks."""
    if not value or _BAD_KEY_CHARS & set(value) or "//" in value or value[0] == "/" or value[-1] == "/":
        raise ConfigError(f"zenoh: {what} {value!r} cannot be part of a Zenoh key: use letters, digits, "
                          f"'-', '_', '.' (and '/' between parts of a prefix)")
    return value


class Publisher:
    """The appliance's Zenoh session: publishes views, poses and stats, answers status, takes control.

    ``status()`` returns a StatsMessage (or a dict of its fields) for the
    ``status`` queryable; ``on_control(msg)`` receives each valid
    ControlMessage. Both run on a Zenoh thread. Publishing never raises into
    the caller: a failed put is counted and logged and the method returns False.
    """

    def __init__(self, cfg: Zenoh, box: str,
                 status: Callable[[], dict | StatsMessage] | None = None,
                 on_control: Callable[[ControlMessage], None] | None = None,
                 resolve: Callable[[str], object] | None = None) -> None:
        self.base = f"{check_key_part(cfg.prefix, 'prefix')}/{check_key_part(box, 'box')}"
        self.box = box
        self._status = status
        self._control = ControlGate(on_control, cfg.control_rate_hz, cfg.control_burst)
        self._lock = threading.Lock()
        self._counts = dict(views=0, poses=0, stats=0, put_errors=0, status_queries=0,
                            status_errors=0)
        self._views: dict[str, zenoh.Publisher] = {}
        self._displays: set[str] = set()
        self._closed = False
        self.exposure = security.exposure(cfg)      # why this listener is open to the network, or ""
        if self.exposure:
            (log.info if cfg.insecure else log.warning)("%s", self.exposure)
        self._session = open_session(cfg, resolve, self.base)
        try:
            s = self._session
            self._pose = s.declare_publisher(
                f"{self.base}/pose", encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
            self._stats = s.declare_publisher(
                f"{self.base}/stats", encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH)
            self._queryable = s.declare_queryable(f"{self.base}/status", self._on_query)
            self._control_sub = s.declare_subscriber(f"{self.base}/control", self._on_control_sample)
            self._display_sub = s.liveliness().declare_subscriber(
                f"{self.base}/display/*", self._on_display, history=True)
            self._token = s.liveliness().declare_token(f"{self.base}/alive")
        except BaseException:
            self._session.close()
            raise

    # -- publishing (the loop's thread) -------------------------------------------------

    def publish_view(self, name: str, jpeg: bytes, meta: FrameMeta) -> bool:
        """Put one JPEG on ``<p>/<box>/view/<name>``; ``meta`` (view and publish time stamped here) rides along."""
        pub = self._views.get(name)
        if pub is None:
            try:
                pub = self._declare_view(name)
            except zenoh.ZError as exc:
                return self._failed(f"{self.base}/view/{name}", exc)
        meta = meta.model_copy(update={"view": name, "publish_ns": time.monotonic_ns()})
        return self._put(pub, jpeg, meta.model_dump_json(), "views")

    def publish_pose(self, msg: PoseMessage) -> bool:
        """Put a PoseMessage on ``<p>/<box>/pose`` (express, INTERACTIVE_HIGH, DROP)."""
        meta = FrameMeta(seq=msg.seq, capture_ns=msg.capture_ns, publish_ns=time.monotonic_ns(),
                         view="pose", width=0, height=0)
        return self._put(self._pose, msg.model_dump_json(), meta.model_dump_json(), "poses")

    def publish_stats(self, msg: StatsMessage) -> bool:
        """Put a StatsMessage on ``<p>/<box>/stats``."""
        return self._put(self._stats, msg.model_dump_json(), None, "stats")

    def _declare_view(self, name: str) -> zenoh.Publisher:
        if not name or set(name) & (_BAD_KEY_CHARS | {"/"}):
            raise ValueError(f"view name {name!r} cannot be a Zenoh key chunk")
        pub = self._session.declare_publisher(
            f"{self.base}/view/{name}", encoding=zenoh.Encoding.IMAGE_JPEG,
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)
        with self._lock:
            self._views[name] = pub
        return pub

    def _put(self, pub: zenoh.Publisher, payload, attachment: str | None, what: str) -> bool:
        try:
            pub.put(payload, attachment=attachment, timestamp=self._session.new_timestamp())
        except zenoh.ZError as exc:
            return self._failed(str(pub.key_expr), exc)
        self._count(what)
        return True

    def _failed(self, key: str, exc: Exception) -> bool:
        n = self._count("put_errors")
        if _worth_logging(n):
            log.warning("zenoh put failed: %s", _zmsg(exc), extra=fields(key=key, count=n))
        return False

    # -- what displays see ---------------------------------------------------------------

    def watched(self, names: list[str]) -> set[str]:
        """Of the views ``names``, those some subscriber matches now (Zenoh's matching status of
        each view's publisher, declared here if it was not yet). A view whose status cannot be
        read counts as watched: rendering one for nobody costs less than a display gone dark."""
        out = set()
        for name in names:
            try:
                pub = self._views.get(name) or self._declare_view(name)
                if pub.matching_status.matching:
                    out.add(name)
            except (zenoh.ZError, ValueError):
                out.add(name)
        return out

    def displays(self) -> int:
        """How many displays are there: declared display tokens, or 1 if only anonymous subscribers match.

        Zenoh tells a publisher only whether some subscriber matches, not how
        many; displays that declare ``<p>/<box>/display/<id>`` (``appliance
        watch`` does) are counted one by one.
        """
        with self._lock:
            named = len(self._displays)
            pubs = [self._pose, *self._views.values()]
        if named:
            return named
        try:
            return int(any(p.matching_status.matching for p in pubs))
        except zenoh.ZError:                 # closed
            return 0

    @property
    def counts(self) -> dict[str, int]:
        """Samples put, failed puts, status queries, control messages by outcome (a copy)."""
        with self._lock:
            out = dict(self._counts)
        c = self._control.counts()
        out.update(controls=c["applied"], controls_bad=c["invalid"], controls_refused=c["refused"],
                   controls_limited=c["rate_limited"], control_errors=c["errors"])
        return out

    def control_counts(self) -> dict[str, int]:
        """Control messages since start: applied, invalid, refused, rate_limited, errors."""
        return self._control.counts()

    @property
    def session(self) -> zenoh.Session:
        return self._session

    # -- callbacks (a Zenoh thread) ------------------------------------------------------

    def _count(self, key: str) -> int:
        with self._lock:
            self._counts[key] += 1
            return self._counts[key]

    def _on_query(self, query: zenoh.Query) -> None:
        # ``with``: drop (finalize) the query now, not whenever Python frees it; a traceback kept
        # by a log handler would otherwise hold it and the asker would wait for its timeout.
        with query:
            self._count("status_queries")
            try:
                if self._status is None:
                    raise LookupError("this appliance has no status source")
                body = StatsMessage.model_validate(self._status()).model_dump_json()
            except Exception as exc:  # a broken status callback must not take the session down
                n = self._count("status_errors")
                if _worth_logging(n):
                    log.warning("status query failed: %s", short_error(exc), extra=fields(count=n))
                query.reply_err(f"status unavailable: {short_error(exc)}")
                return
            query.reply(f"{self.base}/status", body, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _on_control_sample(self, sample: zenoh.Sample) -> None:
        self._control(sample)

    def _on_display(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._displays.add(key)
            else:
                self._displays.discard(key)

    # -- training sessions (appliance/score/) --------------------------------------------

    def serve_sessions(self, on_session_control: Callable[[SessionControl], None]) -> None:
        """Take SessionControl messages on ``<p>/<box>/session/control`` (a key of its own: who
        may start a trainee's session is not who may move a view, ``zenoh.acl`` can tell them
        apart) and hand each valid one to ``on_session_control`` (a Zenoh thread)."""
        self._on_session_control = on_session_control
        with self._lock:
            self._counts.update(session_controls=0, session_controls_bad=0)
        self._session_control_sub = self._session.declare_subscriber(
            f"{self.base}/session/control", self._on_session_control_sample)

    def publish_session(self, msg: SessionMessage) -> bool:
        """Put a SessionMessage on ``<p>/<box>/session`` (DROP at DATA_HIGH, as the stats: once a
        second and at events; the summary is on disk whatever the network does)."""
        pub = getattr(self, "_session_pub", None)
        if pub is None:
            try:
                pub = self._session_pub = self._session.declare_publisher(
                    f"{self.base}/session", encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH)
            except zenoh.ZError as exc:
                return self._failed(f"{self.base}/session", exc)
            with self._lock:
                self._counts.setdefault("sessions", 0)
        return self._put(pub, msg.model_dump_json(), None, "sessions")

    def _on_session_control_sample(self, sample: zenoh.Sample) -> None:
        try:
            raw = sample.payload.to_bytes()
            if sample.kind != zenoh.SampleKind.PUT or len(raw) > SESSION_CONTROL_MAX_BYTES:
                raise ValueError(f"not a put of at most {SESSION_CONTROL_MAX_BYTES} bytes")
            msg = SessionControl.model_validate_json(raw)
        except (ValidationError, ValueError) as exc:
            n = self._count("session_controls_bad")
            if _worth_logging(n):
                log.warning("bad session control ignored: %s", exc, extra=fields(key=str(sample.key_expr), count=n))
            return
        self._count("session_controls")
        log.info("session control: %s", msg.model_dump_json(), extra=fields(key=str(sample.key_expr)))
        self._on_session_control(msg)

    # -- lifetime ------------------------------------------------------------------------

    def close(self) -> None:
        """Withdraw the liveliness token and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._token.undeclare()
        except zenoh.ZError:
            pass
        self._session.close()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _worth_logging(n: int) -> bool:
    """Log the first few of a repeated problem, then every 100th, so a flood cannot fill the journal."""
    return n <= 5 or n % 100 == 0

