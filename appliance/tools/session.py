"""Start and stop a training session on a running appliance, over Zenoh.

A client session to the daemon's endpoint (as ``appliance watch``) subscribes to
``<p>/<box>/session``, waits for the daemon's liveliness token, puts one SessionControl on
``<p>/<box>/session/control`` and waits for the SessionMessage that answers it: ``running``
with the session id it asked for, or ``stopped``. A start names its session id, so sending it
again is harmless (the daemon ignores a start of the session it is running): it is sent
again each second until answered.
"""
from __future__ import annotations

import queue
import time

import zenoh
from pydantic import ValidationError

from appliance.errors import ApplianceError
from appliance.publish.publisher import check_endpoint, open_session
from appliance.publish.schema import SessionControl, SessionMessage
from appliance.tools.watch import client_config

RESEND_S = 1.0


def send(endpoints: list[str], prefix: str, box: str, msg: SessionControl, wait_s: float = 5.0,
         tls=None, auth=None, resolve=None) -> SessionMessage:
    """Send ``msg`` and return the daemon's answer; ApplianceError if none comes within wait_s."""
    for ep in endpoints:
        check_endpoint(ep, "--connect", listen=False)
    base = f"{prefix}/{box}"
    answers: queue.Queue = queue.Queue()
    alive: queue.Queue = queue.Queue()
    session = open_session(client_config(endpoints, prefix, tls, auth), resolve)
    try:
        sub = session.declare_subscriber(f"{base}/session", lambda s: answers.put(s.payload.to_bytes()))
        live = session.liveliness().declare_subscriber(
            f"{base}/alive", lambda s: alive.put(s.kind == zenoh.SampleKind.PUT), history=True)
        try:
            if not alive.get(timeout=wait_s):
                raise queue.Empty
        except queue.Empty:
            raise ApplianceError(f"no appliance {box!r} answers on {', '.join(endpoints)} (its "
                                 f"liveliness token {base}/alive did not come within {wait_s:g} s): "
                                 "is `appliance run` running? check --connect / --box") from None
        end = time.monotonic() + wait_s
        sent = -RESEND_S
        while time.monotonic() < end:
            if time.monotonic() - sent >= RESEND_S and (sent < 0 or msg.action == "start"):
                session.put(f"{base}/session/control", msg.model_dump_json())
                sent = time.monotonic()
            try:
                raw = answers.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                answer = SessionMessage.model_validate_json(raw)
            except ValidationError:
                continue
            if msg.action == "start" and answer.state == "running" and answer.session_id == msg.session_id:
                return answer
            if msg.action == "stop" and answer.state == "stopped" and msg.session_id in ("", answer.session_id):
                return answer
        sub.undeclare()
        live.undeclare()
    finally:
        session.close()
    what = "running" if msg.action == "start" else "stopped (was a session running?)"
    raise ApplianceError(f"the appliance did not say the session is {what} within {wait_s:g} s")
