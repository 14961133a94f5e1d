"""The gate every ``<p>/<box>/control`` sample passes before it may move a viewpoint.

In order: the sample must be a put of at most ``CONTROL_MAX_BYTES``; its source must be within
its rate (``zenoh.control_rate_hz``, ``zenoh.control_burst``) and all sources together within
four times that; the payload must be a valid :class:`~appliance.publish.schema.ControlMessage`
(finite numbers, eye off target, a sane field of view, a usable name). What passes goes to the
pipeline, which may still refuse it (``ControlRefused``: out of the box, beyond
``render.max_viewpoints``). Every outcome is counted; refusals are logged at most once per
10 s per kind, with how many were held back. Nothing here can raise into the session.

A source is the Zenoh id the sender stamps on its sample (source info, else its timestamp's
id; ``appliance watch`` stamps both). The stamp is the sender's own word: the limit per
source keeps a clumsy display from starving the others, the limit on all sources together
holds against one that lies, and who may send control at all is ``zenoh.acl``'s to say.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from typing import Callable

import zenoh
from pydantic import ValidationError

from appliance.errors import ControlRefused
from appliance.logs import Throttled, fields
from appliance.publish.schema import ControlMessage

log = logging.getLogger(__name__)

CONTROL_MAX_BYTES = 64 * 1024      # a control message is a few hundred bytes; larger is refused unread
ALL_SOURCES = 4                    # all sources together may send this many times one source's rate
MAX_SOURCES = 256                  # sources remembered (least recently heard forgotten first)
OUTCOMES = ("applied", "invalid", "refused", "rate_limited", "errors")


class TokenBucket:
    """``rate_hz`` tokens a second, at most ``burst`` saved up; ``take()`` spends one if there is one."""

    def __init__(self, rate_hz: float, burst: int, now: float) -> None:
        self.rate_hz, self.burst = rate_hz, float(burst)
        self.tokens, self.t = float(burst), now

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate_hz)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


def sample_source(sample: zenoh.Sample) -> str:
    """The Zenoh id the sender stamped on ``sample``, or "unstamped"."""
    try:
        info = sample.source_info
        if info is not None:
            return str(info.source_id.zid)
        if sample.timestamp is not None:
            return str(sample.timestamp.get_id())
    except (AttributeError, zenoh.ZError):      # a stamp this version cannot read: one shared bucket
        pass
    return "unstamped"


class ControlGate:
    """Checks, rate-limits and counts control samples, and hands the good ones to ``apply``.

    ``apply(msg)`` runs on the Zenoh thread that delivered the sample; it may raise
    ControlRefused (counted "refused") and must not block.
    """

    def __init__(self, apply: Callable[[ControlMessage], None] | None, rate_hz: float, burst: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._apply = apply
        self._rate_hz, self._burst = rate_hz, burst
        self._clock = clock
        self._lock = threading.Lock()
        self._sources: OrderedDict[str, TokenBucket] = OrderedDict()
        self._all = TokenBucket(rate_hz * ALL_SOURCES, burst * ALL_SOURCES, clock())
        self._counts = {k: 0 for k in OUTCOMES}
        self._throttle = Throttled()

    def counts(self) -> dict[str, int]:
        """Control messages since start by outcome (a copy)."""
        with self._lock:
            return dict(self._counts)

    def __call__(self, sample: zenoh.Sample) -> str:
        """Take one sample; returns its outcome (one of OUTCOMES)."""
        key = str(sample.key_expr)
        source = sample_source(sample)
        if not self._admit(source):
            return self._refuse("rate_limited", f"control from {source} over its rate "
                                f"({self._rate_hz:g}/s, burst {self._burst}; zenoh.control_rate_hz)",
                                key, source)
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                raise ValueError("a delete is not a control message")
            raw = sample.payload.to_bytes()
            if len(raw) > CONTROL_MAX_BYTES:
                raise ValueError(f"{len(raw)} bytes, more than {CONTROL_MAX_BYTES}")
            msg = ControlMessage.model_validate_json(raw)
        except (ValidationError, ValueError) as exc:
            return self._refuse("invalid", f"bad control message ignored: {short_error(exc)}", key, source)
        if self._apply is None:
            return self._done("applied")
        try:
            self._apply(msg)
        except ControlRefused as exc:
            return self._refuse("refused", f"control refused: {exc}", key, source)
        except Exception as exc:  # a broken handler must not take the session down
            n = self._done("errors")
            self._throttle.log(log, logging.ERROR, "errors", "control handler failed on %s: %s: %s",
                               msg.model_dump_json(), type(exc).__name__, exc,
                               extra=fields(key=key, count=n), exc_info=True)
            return "errors"
        return self._done("applied")

    def _admit(self, source: str) -> bool:
        now = self._clock()
        with self._lock:
            bucket = self._sources.pop(source, None) or TokenBucket(self._rate_hz, self._burst, now)
            self._sources[source] = bucket              # most recently heard last
            while len(self._sources) > MAX_SOURCES:
                self._sources.popitem(last=False)
            # a source over its own rate does not spend the shared tokens
            return bucket.take(now) and self._all.take(now)

    def _done(self, outcome: str) -> str:
        with self._lock:
            self._counts[outcome] += 1
            return outcome

    def _refuse(self, outcome: str, text: str, key: str, source: str) -> str:
        self._done(outcome)
        with self._lock:
            n = self._counts[outcome]
        self._throttle.warning(log, outcome, "%s", text, extra=fields(key=key, source=source, count=n))
        return outcome


def short_error(exc: Exception) -> str:
    """A ValidationError's first problem with its field (and how many more); else str(exc)."""
    if isinstance(exc, ValidationError):
        errs = exc.errors()
        first = errs[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(message)"
        more = f" (+{len(errs) - 1} more)" if len(errs) > 1 else ""
        return f"{loc}: {first['msg']}{more}"
    return str(exc)
