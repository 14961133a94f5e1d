"""``[zenoh.tls]``, ``[zenoh.auth]`` and ``[zenoh.acl]`` -> Zenoh's config, checked at start.

What Zenoh 1.x does with these keys was checked by hand (eclipse-zenoh 1.10, loopback); where it
gets something wrong without a word, the check is here, and the error names the key and the fix:

- a connector sends no client certificate unless ``enable_mtls`` is set on its side too;
- a peer whose handshake is refused (certificate, password) retries for ever, logs it at DEBUG
  and opens with no link: a secured peer that connects is made to try once and fail loudly;
- a plain tcp/ endpoint beside tls/ is a way around TLS (gossip even hands its address to other
  nodes): with TLS on, only TLS links may be opened at all (``transport.link.protocols``);
- an access-control rule on a node whose peers have no identity (no mTLS, no user/password)
  matches nobody, and a denied message is dropped silently: ``zenoh.acl`` needs one;
- the connector trusts the public WebPKI roots besides ``root_ca_certificate``, and without a
  CA a private site CA's certificate is refused: a TLS connector must name ``zenoh.tls.ca``.

The access control is the daemon's, on its listener (deny by default). Displays may subscribe
to anything under ``<p>/<box>`` but are sent only views, pose, stats and session, may ask status
and declare their display token; operators may also put control and session/control (start and
stop a training session) and query background/capture (capture the background again); nobody
may put anything else
under the box's keys, so no other node can publish a pose or view that a display would take
for the box's. Behind a router (``mode = "client"``) the daemon sees only the router, so the
rules belong on the router.
"""
from __future__ import annotations

import ipaddress
import logging
import os
import stat
from pathlib import Path
from typing import Callable

from appliance.config.models import Zenoh
from appliance.config.security import CREDENTIAL
from appliance.errors import ConfigError

log = logging.getLogger(__name__)

TLS_PROTOCOLS = ("tls", "quic")        # the endpoints Zenoh's [transport.link.tls] applies to
_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock", "serial")
GUIDE = "README: Securing the operating-room network"


def is_tls(endpoint: str) -> bool:
    return endpoint.partition("/")[0] in TLS_PROTOCOLS


def is_loopback(endpoint: str) -> bool:
    """True for an endpoint only this host can reach (127.0.0.0/8, ::1, localhost, a local socket)."""
    proto, _, addr = endpoint.partition("/")
    if proto in _LOCAL_PROTOCOLS:
        return True
    host = addr.split("?", 1)[0].split("#", 1)[0].rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:                # a host name: whatever it resolves to, assume the network
        return False


def exposure(cfg: Zenoh) -> str:
    """What this config exposes to the network without TLS ("" when nothing): for the journal and doctor."""
    listen = [] if cfg.mode == "client" else list(cfg.listen)
    open_listen = [ep for ep in listen if not is_tls(ep) and not is_loopback(ep)]
    open_connect = [ep for ep in cfg.connect if not is_tls(ep) and not is_loopback(ep)]
    if not open_listen and not open_connect:
        return ""
    where = []
    if open_listen:
        where.append(f"listens on {', '.join(open_listen)}")
    if open_connect:
        where.append(f"connects to {', '.join(open_connect)}")
    return (f"zenoh: {' and '.join(where)} without TLS: anyone on that network can read the views "
            f"and poses, move and add viewpoints, and publish poses and views the displays would take "
            f"for this box's; set [zenoh.tls] with tls/ endpoints and [zenoh.acl] ({GUIDE}), or keep "
            f"zenoh.listen on tcp/127.0.0.1; on a closed lab network set zenoh.insecure = true")


def secret_path(value: str, key: str, resolve: Callable[[str], object] | None) -> Path:
    """The file a ``[zenoh.tls]`` / ``[zenoh.auth]`` value names: ``credential:NAME`` is
    ``$CREDENTIALS_DIRECTORY/NAME`` (systemd LoadCredential=), else a path (relative to the
    config's folder through ``resolve``). ConfigError unless it is a readable file."""
    if value.startswith(CREDENTIAL):
        name = value[len(CREDENTIAL):]
        if not name or "/" in name or name in (".", ".."):
            raise ConfigError(f"zenoh.{key}: {value!r}: a credential is named by one file name, "
                              f"e.g. credential:box0.key")
        folder = os.environ.get("CREDENTIALS_DIRECTORY", "")
        if not folder:
            raise ConfigError(f"zenoh.{key}: {value!r} is a systemd credential, but "
                              f"$CREDENTIALS_DIRECTORY is not set: run under the unit with "
                              f"LoadCredential={name}:/etc/easyvis/tls/{name}, or give a path")
        path = Path(folder) / name
    else:
        path = Path(resolve(value)) if resolve is not None else Path(value)
    shown = f"{path}" if str(path) == value else f"{path} (from {value!r})"
    if not path.is_file():
        raise ConfigError(f"zenoh.{key}: {shown} does not exist or is not a file")
    try:
        path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"zenoh.{key}: cannot read {shown}: {exc.strerror}; give the service user "
                          f"read access, or pass it as a systemd credential (credential:NAME)") from None
    return path


def _pem(path: Path, key: str, kind: str) -> str:
    text = path.read_bytes().decode("ascii", "replace")
    marker = "PRIVATE KEY-----" if kind == "key" else "-----BEGIN CERTIFICATE-----"
    if marker not in text:
        what = "a private key (PEM, -----BEGIN PRIVATE KEY-----)" if kind == "key" else \
            "a certificate (PEM, -----BEGIN CERTIFICATE-----)"
        raise ConfigError(f"zenoh.{key}: {path} is not {what}")
    return str(path)


def _warn_if_others_read(path: Path, key: str) -> None:
    try:
        mode = path.stat().st_mode
    except OSError:
        return
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("zenoh.%s: %s can be read by other users (mode %o): a secret; chmod 600 it or "
                    "pass it as a systemd credential", key, path, stat.S_IMODE(mode))


def apply(doc: dict, cfg: Zenoh, resolve: Callable[[str], object] | None, base: str | None) -> None:
    """Add TLS, user/password and access control to the session config ``doc`` (in place)."""
    listen, connect = doc["listen"]["endpoints"], doc["connect"]["endpoints"]
    link = doc.setdefault("transport", {}).setdefault("link", {})
    secured_connect = False
    if cfg.tls.enabled:
        _tls(link, cfg, listen, connect, resolve)
        secured_connect = bool(connect)
    else:
        for where, eps in (("listen", listen), ("connect", connect)):
            for ep in eps:
                if is_tls(ep):
                    raise ConfigError(
                        f"zenoh.{where}: {ep!r} is a TLS endpoint but [zenoh.tls] is empty: set "
                        f"zenoh.tls.ca, zenoh.tls.cert and zenoh.tls.key ({GUIDE})")
    if cfg.auth.enabled:
        _auth(doc, cfg, listen, connect, resolve)
        secured_connect = secured_connect or bool(cfg.auth.user and connect)
    if secured_connect and cfg.mode == "peer":
        # A peer retries a refused handshake for ever and says so only at DEBUG: try once, fail loudly.
        doc["connect"].update(timeout_ms=0, exit_on_failure=True)
    if cfg.acl.enabled:
        doc["access_control"] = _acl(cfg, listen, base)


def _tls(link: dict, cfg: Zenoh, listen: list[str], connect: list[str], resolve) -> None:
    t = cfg.tls
    for where, eps in (("listen", listen), ("connect", connect)):
        for ep in eps:
            if not is_tls(ep):
                raise ConfigError(
                    f"zenoh.{where}: {ep!r} is not TLS while [zenoh.tls] is set: a plain link beside "
                    f"TLS is a way around it; use tls/{ep.partition('/')[2]}")
    if not listen and not connect:
        raise ConfigError("zenoh.tls: set, but zenoh.listen and zenoh.connect name no tls/ endpoint")
    tls: dict = {}
    if t.mtls or connect:
        if not t.ca:
            why = ("mutual TLS checks every client certificate against it" if t.mtls else
                   "a connector trusts only public WebPKI roots without it and refuses the "
                   "site's router")
            alt = " (or zenoh.tls.mtls = false for server-only TLS on a listener)" if t.mtls and listen else ""
            raise ConfigError(f"zenoh.tls.ca: empty: the site CA's certificate (PEM) is needed, {why}; "
                              f"set zenoh.tls.ca{alt}")
    if t.ca:
        tls["root_ca_certificate"] = _pem(secret_path(t.ca, "tls.ca", resolve), "tls.ca", "cert")
    need_own = bool(listen) or (t.mtls and bool(connect))
    if need_own:
        why = ("a TLS listener shows it to every node that connects" if listen else
               "with mutual TLS the router asks for it")
        for key in ("cert", "key"):
            if not getattr(t, key):
                raise ConfigError(f"zenoh.tls.{key}: empty: this node's {'certificate' if key == 'cert' else 'private key'} "
                                  f"(PEM) is needed, {why}; set zenoh.tls.cert and zenoh.tls.key")
        cert = _pem(secret_path(t.cert, "tls.cert", resolve), "tls.cert", "cert")
        key_path = secret_path(t.key, "tls.key", resolve)
        key = _pem(key_path, "tls.key", "key")
        _warn_if_others_read(key_path, "tls.key")
        if listen:
            tls.update(listen_certificate=cert, listen_private_key=key)
        if connect and t.mtls:
            tls.update(connect_certificate=cert, connect_private_key=key)
    # Both sides: the listener then requires a client certificate, the connector sends one
    # (without enable_mtls it sends none, even with the paths set).
    tls["enable_mtls"] = bool(t.mtls)
    link["tls"] = tls
    link["protocols"] = sorted({ep.partition("/")[0] for ep in (*listen, *connect)})


def _auth(doc: dict, cfg: Zenoh, listen: list[str], connect: list[str], resolve) -> None:
    a = cfg.auth
    usrpwd: dict = {}
    if a.users_file:
        if not listen:
            raise ConfigError("zenoh.auth.users_file: set, but this node listens nowhere (mode "
                              f"{cfg.mode!r}, zenoh.listen {list(cfg.listen)}): the accounts are for "
                              "nodes that connect to a listener; set it on the router, or drop it")
        path = secret_path(a.users_file, "auth.users_file", resolve)
        _warn_if_others_read(path, "auth.users_file")
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines()]
        accounts = [ln for ln in lines if ln and not ln.startswith("#")]
        for n, ln in enumerate(lines, 1):
            if ln and not ln.startswith("#"):
                user, sep, password = ln.partition(":")
                if not sep or not user or not password:
                    raise ConfigError(f"zenoh.auth.users_file: {path} line {n}: not user:password")
        if not accounts:
            raise ConfigError(f"zenoh.auth.users_file: {path} has no user:password line: nobody "
                              f"could connect")
        usrpwd["dictionary_file"] = str(path)
    if bool(a.user) != bool(a.password_file):
        missing = "password_file" if a.user else "user"
        raise ConfigError(f"zenoh.auth.{missing}: empty while zenoh.auth."
                          f"{'user' if a.user else 'password_file'} is set: a node that connects gives "
                          f"both (the password as a file, e.g. credential:zenoh-password)")
    if a.user:
        if not connect:
            raise ConfigError("zenoh.auth.user: set, but zenoh.connect is empty: the user name and "
                              "password are what this node gives when it connects")
        if ":" in a.user:
            raise ConfigError(f"zenoh.auth.user: {a.user!r}: no ':' in a user name")
        path = secret_path(a.password_file, "auth.password_file", resolve)
        _warn_if_others_read(path, "auth.password_file")
        lines = path.read_text(errors="replace").splitlines()
        password = lines[0].strip() if lines else ""
        if not password:
            raise ConfigError(f"zenoh.auth.password_file: {path}: the first line is empty")
        usrpwd.update(user=a.user, password=password)
    if not cfg.tls.enabled and [ep for ep in (*listen, *connect) if not is_loopback(ep)]:
        log.warning("zenoh.auth without TLS: the password is not sent in clear, but everything else "
                    "is; use tls/ endpoints and [zenoh.tls]")
    doc.setdefault("transport", {})["auth"] = {"usrpwd": usrpwd}


def identities(cfg: Zenoh) -> list[str]:
    """What names a connecting node on this listener: "cert" (mTLS common name), "user"."""
    out = []
    if cfg.tls.enabled and cfg.tls.mtls:
        out.append("cert")
    if cfg.auth.users_file:
        out.append("user")
    return out


def _acl(cfg: Zenoh, listen: list[str], base: str | None) -> dict:
    if cfg.mode == "client":
        raise ConfigError("zenoh.acl: this daemon is a client (mode 'client'): everything reaches it "
                          "through the router, and it sees only the router's identity; the rules "
                          "belong on the router. Set zenoh.acl.enabled = false here")
    if not listen:
        raise ConfigError("zenoh.acl: enabled, but zenoh.listen is empty: no node connects to this "
                          "daemon for the rules to apply to")
    if base is None:
        raise ConfigError("zenoh.acl: the box's key prefix is not known here (a tool's session "
                          "cannot carry the daemon's access control)")
    kinds = identities(cfg)
    if not kinds:
        raise ConfigError("zenoh.acl: enabled, but no connecting node has an identity: the rules "
                          "would match nobody and every display would be refused without a word; "
                          "set zenoh.tls.mtls = true (common names) or zenoh.auth.users_file "
                          "(user names)")
    acl = cfg.acl

    def subjects(role: str, names: list[str]) -> list[dict]:
        if not names:
            return [{"id": f"{role}_any"}]         # an empty subject matches every node
        out = []
        if "cert" in kinds:
            out.append({"id": f"{role}_cn", "cert_common_names": list(names)})
        if "user" in kinds:
            out.append({"id": f"{role}_user", "usernames": list(names)})
        return out

    def rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict:
        return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow",
                "key_exprs": [f"{base}/{k}" for k in keys]}

    view_rules = [
        rule("display_declares", "ingress",
             ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], ["**"]),
        rule("display_asks_status", "ingress", ["query"], ["status"]),
        rule("display_token", "ingress", ["liveliness_token"], ["display/*"]),
        rule("box_publishes", "egress", ["put"], ["view/**", "pose", "stats", "session"]),
        rule("box_answers_status", "egress", ["reply", "declare_queryable"], ["status"]),
        rule("box_alive", "egress", ["liveliness_token"], ["alive"]),
        rule("box_counts_displays", "egress", ["declare_liveliness_subscriber"], ["display/*"]),
    ]
    control_rules = [
        rule("operator_puts_control", "ingress", ["put"], ["control", "session/control"]),
        rule("box_takes_control", "egress", ["declare_subscriber"], ["control", "session/control"]),
        rule("operator_asks_background", "ingress", ["query"], ["background/capture"]),
        rule("box_answers_background", "egress", ["declare_queryable", "reply"], ["background/capture"]),
    ]
    operators = subjects("operators", acl.operators) if acl.operators else []
    displays = subjects("displays", acl.displays)
    policies = [{"rules": [r["id"] for r in view_rules],
                 "subjects": [s["id"] for s in displays + operators]}]
    if operators:
        policies.append({"rules": [r["id"] for r in control_rules],
                         "subjects": [s["id"] for s in operators]})
    return {"enabled": True, "default_permission": "deny", "rules": view_rules + control_rules,
            "subjects": displays + operators, "policies": policies}


def open_error_hint(msg: str, cfg: Zenoh) -> str:
    """What to do about a zenoh.open error when TLS or user/password is on ("" when neither applies)."""
    if not (cfg.tls.enabled or cfg.auth.enabled):
        return ""
    if "CertificateRequired" in msg or "no certificates" in msg:
        return ("the other side asks for this node's certificate (mutual TLS): set zenoh.tls.cert and "
                "zenoh.tls.key to a certificate the site CA signed, with zenoh.tls.mtls = true")
    if "UnknownIssuer" in msg or "UnknownCA" in msg:
        return ("the two sides' certificates are not signed by the same CA: zenoh.tls.ca must be the "
                "site CA that signed both (appliance's and display's)")
    if "not valid for name" in msg:
        return ("the other side's certificate does not name the host dialed: connect to a name in its "
                "subjectAltName (e.g. tls/localhost:7447), or reissue it with this name or address")
    if "Missing" in msg and ("TLS" in msg or "certificates" in msg):
        return "set zenoh.tls.ca, zenoh.tls.cert and zenoh.tls.key"
    if "in response to an OpenSyn" in msg:
        return ("the listener refused this node's user name or password: check zenoh.auth.user and "
                "zenoh.auth.password_file")
    if "in response to an InitSyn" in msg:
        return ("the listener wants a user name and password: set zenoh.auth.user and "
                "zenoh.auth.password_file")
    if "Unable to connect" in msg:
        return ("nothing answers there, or the other side refused this node: no certificate or one "
                "from another CA (zenoh.tls.*), or a wrong or missing user name or password "
                "(zenoh.auth.user / password_file)")
    return ""


def describe(cfg: Zenoh) -> str:
    """One phrase for the log and doctor: "mutual TLS, user/password, access control (1 operator)"."""
    parts = []
    if cfg.tls.enabled:
        parts.append("mutual TLS" if cfg.tls.mtls else "TLS")
    if cfg.auth.enabled:
        parts.append("user/password")
    if cfg.acl.enabled:
        n = len(cfg.acl.operators)
        parts.append(f"access control ({n} operator{'s' if n != 1 else ''}, displays: "
                     f"{', '.join(cfg.acl.displays) if cfg.acl.displays else 'any authenticated'})")
    return ", ".join(parts) or "no TLS, no authentication, no access control"


def probe_tls(endpoint: str, cfg: Zenoh, resolve: Callable[[str], object] | None,
              timeout_s: float = 2.0) -> str:
    """Why a TLS handshake with ``endpoint`` fails, as a sentence with the key to fix ("" when it passes).

    A Zenoh client whose handshake is refused says only "Unable to connect"; the reason (a
    missing client certificate, another CA, a name the server certificate does not hold) is in
    a log line Python never sees. The same handshake through Python's ssl module tells it.
    """
    import socket
    import ssl

    proto, _, addr = endpoint.partition("/")
    if proto != "tls":
        return ""
    host, _, port = addr.split("?", 1)[0].split("#", 1)[0].rpartition(":")
    host = host.strip("[]")
    t = cfg.tls
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    if t.ca:
        ctx.load_verify_locations(str(secret_path(t.ca, "tls.ca", resolve)))
    else:
        ctx.load_default_certs()
    if t.mtls and t.cert and t.key:
        ctx.load_cert_chain(str(secret_path(t.cert, "tls.cert", resolve)),
                            str(secret_path(t.key, "tls.key", resolve)))
    try:
        raw = socket.create_connection((host, int(port)), timeout=timeout_s)
    except OSError as exc:
        return f"nothing listens at {host}:{port} ({exc.strerror or exc}): is `appliance run` running there?"
    try:
        with ctx.wrap_socket(raw, server_hostname=host) as s:
            s.settimeout(0.5)           # TLS 1.3: a refused client certificate comes as an alert after
            try:                        # the handshake; silence means the listener took us
                s.recv(1)
            except (TimeoutError, socket.timeout):
                pass
    except ssl.SSLCertVerificationError as exc:
        text = exc.verify_message or str(exc)
        if "mismatch" in text or "not valid for" in text:
            return (f"the certificate at {host}:{port} does not name {host!r}: connect to a name in its "
                    f"subjectAltName (e.g. tls/localhost:{port}), or reissue it with {host}")
        return (f"the certificate at {host}:{port} is not signed by zenoh.tls.ca "
                f"({t.ca or 'the system roots'}): {text}; use the site CA that signed it")
    except ssl.SSLError as exc:
        reason = exc.reason or str(exc)
        if "CERTIFICATE_REQUIRED" in reason:
            return (f"{host}:{port} asks for a client certificate (mutual TLS) and this node showed "
                    f"none: set zenoh.tls.cert and zenoh.tls.key (appliance watch: --tls-cert, --tls-key)")
        if "UNKNOWN_CA" in reason or "BAD_CERTIFICATE" in reason or "DECRYPT_ERROR" in reason:
            return (f"{host}:{port} refuses this node's certificate ({reason}): it must be signed by "
                    f"the site CA the other side trusts (zenoh.tls.cert)")
        return f"the TLS handshake with {host}:{port} fails: {reason}"
    except OSError as exc:
        return f"the TLS handshake with {host}:{port} fails: {exc}"
    finally:
        raw.close()
    return ""
