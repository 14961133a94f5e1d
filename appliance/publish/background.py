"""``<p>/<box>/background/capture``: the queryable through which an operator asks the running
daemon to capture its background again (``appliance background refresh``).

A query, not a put on ``control``: the asker is told at once whether the capture started (the
reply is its BackgroundStatus) or why not (an error reply, one sentence): a request that is not
a valid BackgroundRequest (unknown fields, numbers out of range, not JSON), one over the rate,
one the pipeline refuses (a capture already running, no background file to write). An empty
query asks with the config's defaults. The key is its own so that ``zenoh.acl`` can give it to
operators only. Every outcome is counted; refusals are logged at most once per 10 s per kind.
Nothing here raises into the session.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import zenoh
from pydantic import ValidationError

from appliance.errors import ControlRefused
from appliance.logs import Throttled, fields
from appliance.publish.control import TokenBucket, short_error
from appliance.publish.schema import BackgroundRequest, BackgroundStatus

log = logging.getLogger(__name__)

BACKGROUND_MAX_BYTES = 4096        # a request is a hundred bytes; larger is refused unread
OUTCOMES = ("started", "invalid", "refused", "rate_limited", "errors")


class BackgroundQueries:
    """Answers ``<base>/background/capture`` on ``session``; ``start(req)`` (a Zenoh thread)
    returns the BackgroundStatus the capture started with or raises ControlRefused."""

    def __init__(self, session: zenoh.Session, base: str,
                 start: Callable[[BackgroundRequest], BackgroundStatus], rate_hz: float, burst: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.key = f"{base}/background/capture"
        self._start, self._clock = start, clock
        self._rate_hz, self._burst = rate_hz, burst
        self._bucket = TokenBucket(rate_hz, burst, clock())
        self._lock = threading.Lock()
        self._counts = {k: 0 for k in OUTCOMES}
        self._throttle = Throttled()
        self._queryable = session.declare_queryable(self.key, self._on_query)

    def counts(self) -> dict[str, int]:
        """Requests since start by outcome (a copy)."""
        with self._lock:
            return dict(self._counts)

    def answer(self, raw: bytes) -> tuple[str, str]:
        """(outcome, body): the status JSON when started, else the error sentence."""
        with self._lock:
            admitted = self._bucket.take(self._clock())
        if not admitted:
            return "rate_limited", (f"background capture refused: requests over the rate ({self._rate_hz:g}/s, "
                                    f"burst {self._burst}; zenoh.control_rate_hz)")
        try:
            if len(raw) > BACKGROUND_MAX_BYTES:
                raise ValueError(f"{len(raw)} bytes, more than {BACKGROUND_MAX_BYTES}")
            req = BackgroundRequest.model_validate_json(raw or b"{}")
        except (ValidationError, ValueError) as exc:
            return "invalid", f"bad background request: {short_error(exc)}"
        try:
            status = self._start(req)
        except ControlRefused as exc:
            return "refused", f"background capture refused: {exc}"
        except Exception as exc:  # a broken handler must not take the session down
            log.error("background capture could not start: %s: %s", type(exc).__name__, exc, exc_info=True)
            return "errors", f"background capture could not start: {type(exc).__name__}: {exc}"
        return "started", status.model_dump_json()

    def _on_query(self, query: zenoh.Query) -> None:
        with query:      # finalized now, not when Python frees it: the asker is not left waiting
            payload = query.payload
            outcome, body = self.answer(payload.to_bytes() if payload is not None else b"")
            with self._lock:
                self._counts[outcome] += 1
                n = self._counts[outcome]
            if outcome == "started":
                query.reply(self.key, body, encoding=zenoh.Encoding.APPLICATION_JSON)
                return
            if outcome != "errors":
                self._throttle.warning(log, outcome, "%s", body, extra=fields(key=self.key, count=n))
            query.reply_err(body)
