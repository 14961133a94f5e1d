"""The system checks: off-screen OpenGL through EGL, the Zenoh session on the configured
endpoints (or the running appliance holding them), how the network is secured (TLS, identities,
access control, certificates that expire) and the displays subscribed to it, and the free,
writable disk where recordings go.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import time
from datetime import datetime, timezone
from pathlib import Path

from appliance.tools import doctor as _pkg   # DISPLAY_WAIT_S is read from the package at call time (tests patch it)
from appliance.config import ApplianceConfig
from appliance.errors import ApplianceError
from appliance.tools.doctor.checks import DISK_FAIL_BYTES, DISK_WARN_BYTES, FAIL, PASS, SKIP, WARN, Check


def recording_dir() -> Path:
    """Where `appliance record` and the service keep sessions: $STATE_DIRECTORY or ~/.local/share/easyvis."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) if state else Path.home() / ".local" / "share" / "easyvis"


def _egl() -> Check:
    from appliance.errors import RenderError
    from appliance.render.gl import create_context

    try:
        ctx = create_context()
    except RenderError as exc:
        return Check("egl", FAIL, str(exc), "apt-get install libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri")
    try:
        renderer = ctx.info.get("GL_RENDERER", "?")
        version = ctx.version_code
    finally:
        ctx.release()
    return Check("egl", PASS, f"off-screen OpenGL {version // 100}.{version % 100 // 10} on {renderer}",
                 data={"renderer": renderer})


def _zenoh(cfg: ApplianceConfig) -> list[Check]:
    """The session opens on the configured endpoints; are displays subscribed?"""
    from appliance.errors import ConfigError
    from appliance.publish.publisher import Publisher

    z = cfg.zenoh
    where = f"{z.mode}, listen {list(z.listen) if z.mode == 'peer' else []}, connect {list(z.connect)}"
    try:
        pub = Publisher(z, cfg.box, resolve=cfg.resolve)
    except ConfigError as exc:
        if "already in use" in str(exc):
            return _zenoh_running(cfg, str(exc))
        return [Check("zenoh", FAIL, str(exc), "fix [zenoh] in the config"),
                Check("zenoh.displays", SKIP, "no session")]
    try:
        end = time.monotonic() + _pkg.DISPLAY_WAIT_S
        while pub.displays() == 0 and time.monotonic() < end:
            time.sleep(0.02)
        n = pub.displays()
    finally:
        pub.close()
    return [Check("zenoh", PASS, f"session opens ({where})", data={"endpoints": list(z.listen)}),
            _displays(n)]


def _zenoh_running(cfg: ApplianceConfig, error: str) -> list[Check]:
    """The listen port is taken: if it is the appliance itself, ask it through a client session."""
    import zenoh

    from appliance.config.models import Zenoh
    from appliance.publish.publisher import zenoh_config

    z = cfg.zenoh
    base = f"{z.prefix}/{cfg.box}"
    connect = [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for ep in z.listen]
    try:
        conf = zenoh_config(Zenoh(mode="client", listen=[], connect=connect, prefix=z.prefix, tls=z.tls),
                            cfg.resolve)
        # something that is not Zenoh would hold the handshake for the default 10 s
        conf.insert_json5("transport/unicast/open_timeout", "1000")
        s = zenoh.open(conf)
    except (ApplianceError, zenoh.ZError):
        s = None
    if s is not None:
        try:
            alive = [r for r in s.liveliness().get(f"{base}/alive", timeout=1.0) if r.ok]
            shown = [r for r in s.liveliness().get(f"{base}/display/*", timeout=1.0) if r.ok]
        finally:
            s.close()
        if alive:
            return [Check("zenoh", PASS, f"the running appliance ({base}) holds {', '.join(z.listen)}; "
                          f"checked through it"), _displays(len(shown))]
    return [Check("zenoh", FAIL, error, "stop the program that listens there (`ss -ltnp`) or choose "
                  "another port in zenoh.listen"),
            Check("zenoh.displays", SKIP, "no session")]


CERT_WARN_DAYS = 30


def _security(cfg: ApplianceConfig) -> Check:
    """How the Zenoh network is secured: exposed without TLS (warn), TLS but anyone with a site
    certificate may control (warn), certificates that expire within CERT_WARN_DAYS."""
    from appliance.errors import ConfigError
    from appliance.publish.security import describe, exposure, identities, is_loopback, secret_path
    from appliance.publish.publisher import zenoh_config

    z = cfg.zenoh
    what = describe(z)
    data = {"security": what, "tls": z.tls.enabled, "acl": z.acl.enabled}
    try:
        zenoh_config(z, cfg.resolve, f"{z.prefix}/{cfg.box}")
    except ConfigError as exc:
        return Check("zenoh.security", FAIL, str(exc), "fix [zenoh] in the config (README: Securing the "
                     "operating-room network)", data)
    open_text = exposure(z)
    if open_text:
        if z.insecure:
            return Check("zenoh.security", PASS, f"{open_text.split(': anyone', 1)[0]}, as "
                         f"zenoh.insecure = true says is meant", data=data)
        return Check("zenoh.security", WARN, open_text.removeprefix("zenoh: "),
                     "set [zenoh.tls] and [zenoh.acl] (README: Securing the operating-room network), "
                     "or listen on tcp/127.0.0.1 only", data)
    listen = list(z.listen) if z.mode == "peer" else []
    beyond = [ep for ep in (*listen, *z.connect) if not is_loopback(ep)]
    if not beyond:
        return Check("zenoh.security", PASS, f"loopback only, so reachable from this host alone ({what})",
                     data=data)
    problems: list[tuple[str, str, str]] = []          # (status, what is wrong, the fix)
    if listen and not identities(z):
        problems.append((WARN, f"encrypted, but any node that reaches {', '.join(listen)} may connect, "
                         f"move viewpoints and publish poses",
                         "set zenoh.tls.mtls = true or zenoh.auth.users_file, and [zenoh.acl]"))
    elif listen and not z.acl.enabled:
        problems.append((WARN, "any node with a site certificate or account may move viewpoints and "
                         "publish poses under this box's keys",
                         "set [zenoh.acl] enabled = true with the operators who may control"))
    for key in ("cert", "ca"):
        value = getattr(z.tls, key)
        days = _days_left(secret_path(value, f"tls.{key}", cfg.resolve)) if value else None
        data[f"{key}_days_left"] = days
        if days is not None and days < CERT_WARN_DAYS:
            problems.append((FAIL if days < 0 else WARN,
                             f"zenoh.tls.{key} " + ("has expired" if days < 0 else
                                                    f"expires in {days} day{'s' if days != 1 else ''}"),
                             "issue a new certificate from the site CA and restart the service"))
    if not problems:
        return Check("zenoh.security", PASS, what, data=data)
    status = FAIL if any(p[0] == FAIL for p in problems) else WARN
    return Check("zenoh.security", status, f"{what}: {'; '.join(p[1] for p in problems)}",
                 "; ".join(dict.fromkeys(p[2] for p in problems)), data)


def _days_left(pem) -> int | None:
    """Days until the certificate ``pem`` expires (the openssl CLI; None when it cannot tell)."""
    try:
        out = subprocess.run(["openssl", "x509", "-noout", "-enddate", "-in", str(pem)],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0 or "notAfter=" not in out.stdout:
        return None
    try:                                  # notAfter=Dec 18 17:52:20 2026 GMT
        end = datetime.strptime(out.stdout.split("=", 1)[1].strip(), "%b %d %H:%M:%S %Y %Z")
    except ValueError:
        return None
    return int((end.replace(tzinfo=timezone.utc) - datetime.now(timezone.utc)).total_seconds() // 86400)


def _displays(n: int) -> Check:
    if n:
        return Check("zenoh.displays", PASS, f"{n} display(s) subscribed", data={"displays": n})
    return Check("zenoh.displays", WARN, "no display subscribed",
                 "start `appliance watch --connect <this box>` on the display PC, or check the network",
                 {"displays": 0})


def _disk() -> Check:
    d = recording_dir()
    probe = d
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    data = {"path": str(d), "free_bytes": free}
    detail = f"{free / 1e9:.1f} GB free for recordings in {d}"
    if probe == d and not os.access(d, os.W_OK | os.X_OK):
        return Check("disk", FAIL, f"{d} is not writable", "give the service user write access "
                     "(the unit's StateDirectory=)", data)
    if free < DISK_FAIL_BYTES or free < DISK_WARN_BYTES:
        return Check("disk", FAIL if free < DISK_FAIL_BYTES else WARN, detail,
                     f"delete old sessions from {d} or give it a bigger disk", data)
    return Check("disk", PASS, detail, data=data)
