"""``appliance background refresh``: ask the running appliance to capture its background again,
over Zenoh, and follow it until the new mesh is drawn.

A client session to the daemon's endpoint (as ``appliance watch``) waits until the daemon's
``<p>/<box>/background/capture`` queryable is there, asks it once (a query is not sent again:
a second one would be refused as a capture already running) and takes the reply: the
capture's first BackgroundStatus, or the daemon's sentence why not, raised as ApplianceError.
Then it asks ``<p>/<box>/status`` every second and hands each new background line to
``progress`` until the capture is done or failed.
"""
from __future__ import annotations

import json
import time
from typing import Callable

import zenoh
from pydantic import ValidationError

from appliance.errors import ApplianceError
from appliance.publish.publisher import check_endpoint, open_session
from appliance.publish.schema import BackgroundRequest, BackgroundStatus
from appliance.tools.watch import client_config

POLL_S = 1.0
ENDED = ("done", "failed")


def ask(session: zenoh.Session, base: str, req: BackgroundRequest, wait_s: float) -> BackgroundStatus:
    """Send ``req`` once the daemon's queryable is there; its reply, or ApplianceError with its reason."""
    key = f"{base}/background/capture"
    querier = session.declare_querier(key, timeout=wait_s)
    try:
        end = time.monotonic() + wait_s
        while not querier.matching_status.matching:
            if time.monotonic() > end:
                raise ApplianceError(f"no appliance answers {key} within {wait_s:g} s: is `appliance run` "
                                     f"running for box {base.rsplit('/', 1)[1]!r}? (with zenoh.acl on, only "
                                     "zenoh.acl.operators may ask it; check --connect / --box)")
            time.sleep(0.01)
        for reply in querier.get(payload=req.model_dump_json()):
            if reply.ok is None:
                raise ApplianceError(reply.err.payload.to_string())
            return BackgroundStatus.model_validate_json(reply.ok.payload.to_bytes())
    finally:
        querier.undeclare()
    raise ApplianceError(f"{key} did not answer within {wait_s:g} s")


def current(session: zenoh.Session, base: str, wait_s: float) -> BackgroundStatus | None:
    """The daemon's background status now (None: no answer, or no capture asked since start)."""
    for reply in session.get(f"{base}/status", timeout=wait_s):
        if reply.ok is None:
            return None
        # only the background part: a stage's median before its first frame set is NaN, which
        # JSON carries as null and a whole StatsMessage would not validate
        try:
            part = json.loads(reply.ok.payload.to_bytes()).get("background")
            return None if part is None else BackgroundStatus.model_validate(part)
        except (ValueError, AttributeError, ValidationError):
            return None
    return None


def refresh(endpoints: list[str], prefix: str, box: str, req: BackgroundRequest, *, wait_s: float = 5.0,
            follow_s: float = 600.0, tls=None, auth=None, resolve=None,
            progress: Callable[[BackgroundStatus], None] | None = None) -> BackgroundStatus:
    """Ask for a capture and follow it for up to ``follow_s`` (0: return once it started); the
    last status. ApplianceError when it is refused or fails."""
    for ep in endpoints:
        check_endpoint(ep, "--connect", listen=False)
    base = f"{prefix}/{box}"
    session = open_session(client_config(endpoints, prefix, tls, auth), resolve)
    try:
        status = ask(session, base, req, wait_s)
        if progress:
            progress(status)
        end = time.monotonic() + follow_s
        while status.state not in ENDED and time.monotonic() < end:
            time.sleep(POLL_S)
            now = current(session, base, wait_s)
            if now is None:
                continue
            if progress and (now.state, now.text) != (status.state, status.text):
                progress(now)
            status = now
    finally:
        session.close()
    if status.state == "failed":
        raise ApplianceError(status.text)
    return status
