"""``appliance router``: the operating-room's Zenoh router, a Python session in ``mode: "router"``
(there is no zenohd on PyPI or apt), from a JSON5 file such as ``config/or-router.json5``.

The file is Zenoh's own config, read by ``zenoh.Config.from_file``; what is added here:
relative certificate and key paths are taken from the file's folder (Zenoh would take them
from wherever the router was started), ``credential:NAME`` is a systemd credential as in the
daemon's ``[zenoh.tls]``, and the mistakes that would leave the room's network open without a
word are refused: a mode other than router, a plain listener beyond loopback (unless
``--insecure``), access control that is off or allows by default.
"""
from __future__ import annotations

import json
import logging
import signal
import threading
import time
from pathlib import Path

from appliance.errors import ConfigError, StartError
from appliance.publish.security import is_loopback, is_tls, secret_path

log = logging.getLogger(__name__)

PATH_KEYS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_certificate",
             "transport/link/tls/listen_private_key", "transport/link/tls/connect_certificate",
             "transport/link/tls/connect_private_key", "transport/auth/usrpwd/dictionary_file")


def _get(conf, key: str):
    try:
        return json.loads(conf.get_json(key))
    except Exception:           # a key the file does not set (zenoh raises for an unset section)
        return None


def load(path: str | Path, listen: list[str] | None = None, insecure: bool = False):
    """(zenoh.Config, listen endpoints) of the router in ``path``: paths resolved, ``listen``
    (when given) in place of the file's endpoints, checked. ConfigError (naming the file and key) when it cannot work
    or would leave the network open."""
    import zenoh

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such router config; start from config/or-router.json5")
    try:
        conf = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ConfigError(f"{path}: {str(exc).split(' at /', 1)[0]}") from None
    where = f"{path}"
    if _get(conf, "mode") != "router":
        raise ConfigError(f"{where}: mode is {_get(conf, 'mode')!r}; this is the router's config: "
                          f"mode: \"router\" (boxes and displays are its clients)")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    eps = _get(conf, "listen/endpoints")
    eps = eps.get("router", []) if isinstance(eps, dict) else list(eps or [])
    if not eps:
        raise ConfigError(f"{where}: listen.endpoints is empty: no box or display could reach the router")
    folder = path.parent
    for key in PATH_KEYS:
        value = _get(conf, key)
        if value:
            name = key.replace("/", ".")
            try:
                p = secret_path(value, name, lambda v: v if Path(v).is_absolute() else folder / v)
            except ConfigError as exc:
                raise ConfigError(f"{where}: {str(exc).removeprefix('zenoh.')}") from None
            conf.insert_json5(key, json.dumps(str(p)))
    open_eps = [ep for ep in eps if not is_tls(ep) and not is_loopback(ep)]
    if open_eps and not insecure:
        raise ConfigError(f"{where}: listens on {', '.join(open_eps)} without TLS: anyone on that "
                          f"network could read every box's views and poses and move their viewpoints; "
                          f"use tls/ endpoints with transport.link.tls (config/or-router.json5), or "
                          f"--insecure on a closed lab network")
    if any(is_tls(ep) for ep in eps) and not _get(conf, "transport/link/tls/listen_certificate"):
        raise ConfigError(f"{where}: a tls/ endpoint without transport.link.tls.listen_certificate and "
                          f"listen_private_key (appliance certs router NAME)")
    acl = _get(conf, "access_control") or {}
    if not insecure and not (acl.get("enabled") and acl.get("default_permission") == "deny"):
        raise ConfigError(f"{where}: access_control is off or allows by default: any node with a site "
                          f"certificate could publish poses under any box's keys; set "
                          f"access_control.enabled = true, default_permission: \"deny\" (as in "
                          f"config/or-router.json5), or --insecure")
    return conf, eps


def open_router(path: str | Path, listen: list[str] | None = None, insecure: bool = False):
    """(the router's open zenoh.Session, its listen endpoints)."""
    import zenoh

    conf, eps = load(path, listen, insecure)
    try:
        return zenoh.open(conf), eps
    except zenoh.ZError as exc:
        msg = str(exc).split(" at /", 1)[0]
        hint = ("another router or appliance already listens there" if "already in use" in msg else
                "check listen.endpoints and transport.link.tls in the file")
        raise ConfigError(f"{path}: the router cannot open: {msg}; {hint}") from None


def run(path: str | Path, listen: list[str] | None = None, insecure: bool = False,
        duration_s: float | None = None) -> int:
    """Route until SIGTERM/SIGINT (or ``duration_s``): systemd's READY=1 once open, STATUS= with
    the links once a second."""
    from appliance.logs import setup_logging
    from appliance.service.notify import Notifier

    setup_logging()
    notifier = Notifier()
    try:
        session, eps = open_router(path, listen, insecure)
    except ConfigError as exc:
        notifier.status(f"not started: {str(exc)[:200]}")
        raise StartError(str(exc)) from None
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    log.info("router %s listening on %s", session.info.zid(), eps)
    notifier.ready(f"routing on {eps}")
    end = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.wait(1.0) and (end is None or time.monotonic() < end):
            links = list(session.info.links())
            names = sorted({ln.auth_identifier or "?" for ln in links})
            notifier.status(f"{len(links)} link(s): {', '.join(names) or 'none'}")
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        notifier.stopping("stopping")
        session.close()
        notifier.close()
    return 0
