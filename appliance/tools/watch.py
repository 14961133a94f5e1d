"""``appliance watch``: a small Zenoh client that shows what one appliance publishes.

It opens its own client session to the daemon's endpoint (or the OR network's
router), declares a display token (``<p>/<box>/display/<id>``, counted by the
daemon), subscribes to ``<p>/<box>/**`` and prints once a second, per key: the
rate, the latency, the payload size and the gaps in ``seq`` (frame sets that did
not arrive: skipped by the daemon when it runs over budget, or dropped on the
way because this display was slow; the daemon's stats line tells which).

Latency: ``cap->rx`` is this process's CLOCK_MONOTONIC at receipt minus the
sample's ``capture_ns``; ``pub->rx`` the same from ``publish_ns`` (the Zenoh
part alone). Both stamps come from the daemon's CLOCK_MONOTONIC, so they mean
something only when watch runs on the daemon's host (a loopback endpoint); over
a network they are not shown.

The subscriber callback only queues samples; parsing and writing files happen
on the main thread, so a slow disk cannot stall the Zenoh session.

On a secured network (``tls/`` endpoints, ``[zenoh.tls]``, ``[zenoh.auth]``) watch
connects with the display's own certificate and key, or user name and password
(``--tls-cert``/``--tls-key``, ``--user``/``--password-file``), checked against the
site CA (``--tls-ca``, default the config's ``zenoh.tls.ca``). A control message is
stamped with this session's Zenoh id, the source the daemon rate-limits by.
"""
from __future__ import annotations

import json
import queue
import re
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import zenoh
from pydantic import ValidationError

from appliance.config.models import Zenoh
from appliance.config.security import ZenohAuth, ZenohTls
from appliance.errors import ConfigError
from appliance.publish.publisher import check_endpoint, daemon_endpoints, open_session  # noqa: F401 (daemon_endpoints: for the CLI)
from appliance.publish.schema import ControlMessage, FrameMeta, StatsMessage

QUEUE_MAX = 2000          # samples waiting for the main thread; beyond this watch drops (and says so)
REPLY_TIMEOUT_S = 2.0
ALIVE_WAIT_S = 1.0
_LOOPBACK = ("127.", "localhost", "[::1]", "::1")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}$")


def same_host(endpoints: list[str]) -> bool:
    """True when every endpoint is on this host, so the daemon's monotonic clock is ours."""
    def local(ep: str) -> bool:
        proto, _, addr = ep.partition("/")
        return proto.startswith("unix") or addr.startswith(_LOOPBACK)
    return all(local(ep) for ep in endpoints)


def parse_control(text: str) -> ControlMessage:
    """``'side eye=0,-200,100 target=0,0,20 fov=50'`` -> ControlMessage."""
    name, *items = text.split()
    kw: dict[str, object] = {"name": name}
    for item in items:
        key, eq, value = item.partition("=")
        try:
            if key in ("eye", "target") and eq:
                xyz = tuple(float(v) for v in value.split(","))
                if len(xyz) != 3:
                    raise ValueError
                kw[key] = xyz
            elif key in ("fov", "fov_deg") and eq:
                kw["fov_deg"] = float(value)
            else:
                raise KeyError(key)
        except KeyError:
            raise ConfigError(f"--control: unknown item {item!r}; use eye=x,y,z target=x,y,z fov=deg") from None
        except ValueError:
            raise ConfigError(f"--control: {item!r}: {key} needs "
                              f"{'three numbers x,y,z' if key != 'fov' else 'a number'}") from None
    try:
        return ControlMessage.model_validate(kw)
    except ValidationError as exc:
        errs = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'message'}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"--control {text!r}: {errs}") from None


@dataclass
class KeyStats:
    """What arrived on one key: this second (``n``, ``nbytes``, latencies) and in total."""

    n: int = 0
    nbytes: int = 0
    cap_ms: list[float] = field(default_factory=list)
    pub_ms: list[float] = field(default_factory=list)
    total: int = 0
    total_bytes: int = 0
    all_cap_ms: list[float] = field(default_factory=list)
    all_pub_ms: list[float] = field(default_factory=list)
    gaps: int = 0
    last_seq: int | None = None
    note: str = ""

    def add(self, size: int, meta: FrameMeta | None, rx_ns: int) -> None:
        self.n += 1
        self.total += 1
        self.nbytes += size
        self.total_bytes += size
        if meta is None:
            return
        cap, pub = (rx_ns - meta.capture_ns) / 1e6, (rx_ns - meta.publish_ns) / 1e6
        self.cap_ms.append(cap)
        self.pub_ms.append(pub)
        self.all_cap_ms.append(cap)
        self.all_pub_ms.append(pub)
        if self.last_seq is not None and meta.seq > self.last_seq + 1:
            self.gaps += meta.seq - self.last_seq - 1
        self.last_seq = meta.seq

    def line(self, key: str, width: int, clock_ok: bool) -> str:
        size = f"{self.nbytes / self.n / 1000:7.1f} kB" if self.n else "      - kB"
        text = f"{key:<{width}} {self.n:5d}/s {size}"
        if self.cap_ms and clock_ok:
            text += (f"  cap->rx {statistics.median(self.cap_ms):6.1f} ms (max {max(self.cap_ms):6.1f})"
                     f"  pub->rx {statistics.median(self.pub_ms):5.2f} ms")
        if self.last_seq is not None:
            text += f"  seq gaps {self.gaps}"
        if self.note:
            text += f"  {self.note}"
        self.n, self.nbytes, self.cap_ms, self.pub_ms = 0, 0, [], []
        return text


def client_config(endpoints: list[str], prefix: str, tls: ZenohTls | None = None,
                  auth: ZenohAuth | None = None) -> Zenoh:
    """The Zenoh client config a display uses: ``endpoints``, and its own TLS identity / account."""
    return Zenoh(mode="client", listen=[], connect=list(endpoints), prefix=prefix,
                 tls=tls or ZenohTls(), auth=auth or ZenohAuth())


def watch(endpoints: list[str], prefix: str, box: str, *, duration: float | None = None,
          save: Path | None = None, control: ControlMessage | None = None, status: bool = False,
          stream: bool = True, out: TextIO = sys.stdout, tls: ZenohTls | None = None,
          auth: ZenohAuth | None = None, resolve=None) -> dict[str, KeyStats]:
    """Connect, optionally send ``control`` / ask ``status``, then print what arrives until ``duration``.

    Returns the per-key stats (for tests and scripts). ``duration`` None or 0
    with ``stream``: until Ctrl-C. ``tls`` / ``auth``: this display's identity on a
    secured network (paths through ``resolve``, as in a config).
    """
    for ep in endpoints:
        check_endpoint(ep, "--connect", listen=False)
    base = f"{prefix}/{box}"
    session = open_session(client_config(endpoints, prefix, tls, auth), resolve)
    stats: dict[str, KeyStats] = {}
    try:
        token = session.liveliness().declare_token(f"{base}/display/{session.zid()}")
        # A subscriber with history rather than a liveliness get: just after connecting, a get
        # can come back empty; the subscriber also reports the daemon leaving and coming back.
        alive_q: queue.Queue = queue.Queue()
        alive_sub = session.liveliness().declare_subscriber(
            f"{base}/alive", lambda s: alive_q.put(s.kind == zenoh.SampleKind.PUT), history=True)
        try:
            alive = alive_q.get(timeout=ALIVE_WAIT_S)
        except queue.Empty:
            alive = False
        print(f"connected to {', '.join(endpoints)}: {base} is "
              f"{'alive' if alive else 'NOT alive (no ' + base + '/alive token)'}", file=out)
        if control is not None:
            _send_control(session, base, control, out)
        if status:
            _ask_status(session, base, out)
        if stream:
            stats = _stream(session, base, endpoints, duration, save, alive_q, out)
        alive_sub.undeclare()
        token.undeclare()
    finally:
        session.close()
    return stats


def _send_control(session: zenoh.Session, base: str, msg: ControlMessage, out: TextIO) -> None:
    pub = session.declare_publisher(f"{base}/control", encoding=zenoh.Encoding.APPLICATION_JSON,
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
    t_end = time.monotonic() + REPLY_TIMEOUT_S
    while not pub.matching_status.matching:
        if time.monotonic() > t_end:
            raise ConfigError(f"--control: nobody subscribes to {base}/control within "
                              f"{REPLY_TIMEOUT_S:.0f} s: is `appliance run` running for box "
                              f"{base.rsplit('/', 1)[1]!r}? (with zenoh.acl on, the daemon shows its "
                              f"control key only to zenoh.acl.operators)")
        time.sleep(0.01)
    # stamped with this session's id: the source the daemon's rate limit counts
    pub.put(msg.model_dump_json(), timestamp=session.new_timestamp())
    print(f"sent to {base}/control: {msg.model_dump_json()}", file=out)


def _ask_status(session: zenoh.Session, base: str, out: TextIO) -> None:
    t_end = time.monotonic() + REPLY_TIMEOUT_S
    while (left := t_end - time.monotonic()) > 0:
        for reply in session.get(f"{base}/status", timeout=left):
            if reply.ok is not None:
                body = json.loads(reply.ok.payload.to_bytes())
                print(f"status of {base}:\n{json.dumps(body, indent=2)}", file=out)
            else:
                print(f"status of {base}: error: {reply.err.payload.to_string()}", file=out)
            return
        time.sleep(0.05)          # no queryable known yet (e.g. just connected): ask again
    raise ConfigError(f"--status: no answer from {base}/status within {REPLY_TIMEOUT_S:.0f} s: is "
                      f"`appliance run` running for box {base.rsplit('/', 1)[1]!r}?")


def _stream(session: zenoh.Session, base: str, endpoints: list[str], duration: float | None,
            save: Path | None, alive_q: queue.Queue, out: TextIO) -> dict[str, KeyStats]:
    q: queue.Queue = queue.Queue(maxsize=QUEUE_MAX)
    overflow = [0]

    def on_sample(sample: zenoh.Sample) -> None:   # a Zenoh thread: hand over, nothing more
        try:
            q.put_nowait((time.monotonic_ns(), str(sample.key_expr), sample.payload, sample.attachment))
        except queue.Full:
            overflow[0] += 1

    clock_ok = same_host(endpoints)
    print(f"watching {base}/** -- latency "
          + ("cap->rx / pub->rx: receive time minus the daemon's capture / publish time on the same "
             "host's monotonic clock (loopback: meaningful)" if clock_ok else
             "not shown: the daemon is on another host, its monotonic clock is not ours"), file=out)
    stats: dict[str, KeyStats] = {}
    sub = session.declare_subscriber(f"{base}/**", on_sample)
    start = time.monotonic()
    deadline = start + duration if duration else float("inf")
    next_tick = start + 1.0
    try:
        while True:
            now = time.monotonic()
            if now >= deadline:
                break
            try:
                rx_ns, key, payload, attachment = q.get(timeout=max(0.0, min(next_tick, deadline) - now))
            except queue.Empty:
                pass
            else:
                _handle(stats.setdefault(key, KeyStats()), key, rx_ns, payload, attachment, save)
            if time.monotonic() >= next_tick:
                while not alive_q.empty():
                    print(f"{base}: daemon {'is back' if alive_q.get() else 'went away (alive token gone)'}",
                          file=out)
                _tick(stats, time.monotonic() - start, clock_ok, overflow[0], out)
                next_tick += 1.0
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
    _summary(stats, time.monotonic() - start, clock_ok, overflow[0], out)
    return stats


def _handle(ks: KeyStats, key: str, rx_ns: int, payload: zenoh.ZBytes, attachment: zenoh.ZBytes | None,
            save: Path | None) -> None:
    data = payload.to_bytes()
    meta = None
    if attachment is not None:
        try:
            meta = FrameMeta.model_validate_json(attachment.to_bytes())
        except ValidationError:
            ks.note = "bad attachment"
    ks.add(len(data), meta, rx_ns)
    if key.endswith("/stats"):
        try:
            s = StatsMessage.model_validate_json(data)
            ks.note = (f"daemon: {s.fps:.1f} fps, latency {s.latency.median_ms:.1f}/{s.latency.p99_ms:.1f} ms "
                       f"(median/p99), dropped {s.frames_dropped}, misses {s.deadline_misses}")
        except ValidationError:
            ks.note = "not a StatsMessage"
    elif save is not None and "/view/" in key and meta is not None:
        view = key.rsplit("/", 1)[1]
        if not _SAFE_NAME.match(view):           # it becomes a folder name: no "..", no hidden files
            ks.note = "view name not usable as a folder"
            return
        if data[:2] != b"\xff\xd8" or data[-2:] != b"\xff\xd9":
            ks.note = "not a complete JPEG"
            return
        folder = save / view
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{meta.seq:08d}.jpg").write_bytes(data)


def _tick(stats: dict[str, KeyStats], t: float, clock_ok: bool, overflow: int, out: TextIO) -> None:
    width = max((len(k) for k in stats), default=10)
    head = f"[{t:5.0f} s]"
    if not stats:
        print(f"{head} nothing received yet", file=out)
    for key in sorted(stats):
        print(f"{head} {stats[key].line(key, width, clock_ok)}", file=out)
        head = " " * len(head)
    if overflow:
        print(f"{' ' * len(head)} watch itself fell behind: {overflow} samples dropped here", file=out)
    out.flush()


def _summary(stats: dict[str, KeyStats], t: float, clock_ok: bool, overflow: int, out: TextIO) -> None:
    print(f"summary over {t:.1f} s:", file=out)
    for key in sorted(stats):
        ks = stats[key]
        text = f"  {key}: {ks.total} samples ({ks.total / max(t, 1e-9):.1f}/s), {ks.total_bytes / 1e6:.2f} MB"
        if ks.all_cap_ms and clock_ok:
            cap = sorted(ks.all_cap_ms)
            pub = sorted(ks.all_pub_ms)
            text += (f", cap->rx median {statistics.median(cap):.2f} ms p99 {_p99(cap):.2f} ms"
                     f", pub->rx median {statistics.median(pub):.2f} ms p99 {_p99(pub):.2f} ms")
        if ks.last_seq is not None:
            text += f", seq gaps {ks.gaps}"
        print(text, file=out)
    if overflow:
        print(f"  watch dropped {overflow} samples it could not keep up with", file=out)


def _p99(sorted_values: list[float]) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(0.99 * len(sorted_values)))]
