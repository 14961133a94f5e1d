"""The secured operating-room network: real Zenoh sessions over TLS on 127.0.0.1 (a free port per
test, scouting off), certificates made here with the openssl CLI: a site CA, the box, an operator
display, a viewer display, and a rogue whose certificate another CA signed."""
from __future__ import annotations

import io
import json
import logging
import os
import shutil
import subprocess
import threading
import time
from argparse import Namespace
from pathlib import Path

import pytest
import zenoh

from appliance.config import parse_config
from appliance.config.models import Zenoh
from appliance.config.security import ZenohAcl, ZenohAuth, ZenohTls
from appliance.errors import ConfigError
from appliance.publish.publisher import Publisher, open_session, zenoh_config
from appliance.publish.schema import ControlMessage, FrameMeta, PoseMessage
from appliance.publish.security import describe, exposure, is_loopback
from appliance.tools.watch import watch
from loopback import free_port, wait_until

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")

PREFIX = "easyvis-sec"
BOX = "box0"
BASE = f"{PREFIX}/{BOX}"
GUIDE = "(README: Securing the operating-room network)"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _leaf(d: Path, ca: str, name: str, cn: str) -> None:
    (d / "leaf.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                "extendedKeyUsage=serverAuth,clientAuth\n"
                                "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}", cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "leaf.cnf", cwd=d)
    os.chmod(d / f"{name}.key", 0o600)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """ca (the site's), box0, op (CN display-op), viewer (CN viewer); rogue: CN display-op, another CA."""
    d = tmp_path_factory.mktemp("pki")
    _ca(d, "ca")
    _ca(d, "otherca")
    for name, cn in (("box0", "box0"), ("op", "display-op"), ("viewer", "viewer")):
        _leaf(d, "ca", name, cn)
    _leaf(d, "otherca", "rogue", "display-op")
    (d / "users.txt").write_text("display-op:op-secret\nviewer:viewer-secret\n")
    for name, text in (("op.pw", "op-secret\n"), ("viewer.pw", "viewer-secret\n"), ("bad.pw", "guess\n")):
        (d / name).write_text(text)
    for f in ("users.txt", "op.pw", "viewer.pw", "bad.pw"):
        os.chmod(d / f, 0o600)
    return d


def tls(pki: Path, who: str | None = "box0", mtls: bool = True, ca: str = "ca") -> ZenohTls:
    if who is None:
        return ZenohTls(ca=str(pki / f"{ca}.pem"), mtls=mtls)
    return ZenohTls(ca=str(pki / f"{ca}.pem"), cert=str(pki / f"{who}.pem"), key=str(pki / f"{who}.key"),
                    mtls=mtls)


def daemon_cfg(pki: Path, *, acl: bool = True, mtls: bool = True, auth: bool = False) -> Zenoh:
    return Zenoh(mode="peer", listen=[f"tls/127.0.0.1:{free_port()}"], prefix=PREFIX,
                 tls=tls(pki, "box0", mtls=mtls),
                 auth=ZenohAuth(users_file=str(pki / "users.txt")) if auth else ZenohAuth(),
                 acl=ZenohAcl(enabled=acl, operators=["display-op"]))


def client_cfg(daemon: Zenoh, tls_: ZenohTls, auth: ZenohAuth = ZenohAuth(), mode: str = "client") -> Zenoh:
    port = daemon.listen[0].rsplit(":", 1)[1]
    return Zenoh(mode=mode, listen=[], connect=[f"tls/localhost:{port}"], prefix=PREFIX, tls=tls_, auth=auth)


@pytest.fixture
def sessions():
    opened: list[zenoh.Session] = []

    def _open(cfg: Zenoh) -> zenoh.Session:
        opened.append(open_session(cfg))
        return opened[-1]

    yield _open
    for s in opened:
        s.close()


def pose(seq: int) -> PoseMessage:
    return PoseMessage(box=BOX, seq=seq, capture_ns=time.monotonic_ns(), tools=[], beans=[])


def test_mtls_daemon_refuses_a_client_without_a_certificate_or_from_another_ca(pki, sessions):
    d = daemon_cfg(pki, acl=False)
    with Publisher(d, BOX) as pub:
        with pytest.raises(ConfigError, match=r"asks for a client certificate \(mutual TLS\) and this "
                                              r"node showed none: set zenoh.tls.cert and zenoh.tls.key"):
            open_session(client_cfg(d, tls(pki, None, mtls=False)))
        with pytest.raises(ConfigError, match=r"refuses this node's certificate \(TLSV1_ALERT_UNKNOWN_CA\): "
                                              r"it must be signed by the site CA"):
            open_session(client_cfg(d, tls(pki, "rogue")))
        # a peer would retry for ever and say so only at DEBUG: a secured peer tries once, loudly
        with pytest.raises(ConfigError, match=r"received fatal alert: CertificateRequired.*asks for this "
                                              r"node's certificate \(mutual TLS\)"):
            open_session(client_cfg(d, tls(pki, None, mtls=False), mode="peer"))
        # the site's CA on both sides: in, and the daemon sees who (the certificate's CN)
        s = sessions(client_cfg(d, tls(pki, "viewer")))
        assert wait_until(lambda: any(link.auth_identifier == "viewer"
                                      for link in pub.session.info.links()))
        assert list(s.info.routers_zid()) or list(s.info.peers_zid())


def test_a_viewer_cannot_put_control_an_operator_can(pki, sessions):
    d = daemon_cfg(pki)
    got: list[ControlMessage] = []
    with Publisher(d, BOX, on_control=got.append) as pub:
        viewer = sessions(client_cfg(d, tls(pki, "viewer")))
        op = sessions(client_cfg(d, tls(pki, "op")))
        for i in range(3):
            viewer.put(f"{BASE}/control", ControlMessage(name="viewer", eye=(0, 0, 300 + i)).model_dump_json())
        time.sleep(0.3)
        op.put(f"{BASE}/control", ControlMessage(name="op", eye=(0, 0, 300)).model_dump_json())
        assert wait_until(lambda: got)
        time.sleep(1.0)                                  # the viewer's would have come by now
        assert [m.name for m in got] == ["op"]
        # dropped on the way in, not refused by the gate: the daemon never saw them
        assert pub.control_counts()["applied"] == 1 and sum(pub.control_counts().values()) == 1


def test_nobody_but_the_box_publishes_its_pose_or_views(pki, sessions):
    d = daemon_cfg(pki)
    with Publisher(d, BOX) as pub:
        display = sessions(client_cfg(d, tls(pki, "viewer")))
        seen: list[tuple[str, bytes]] = []
        display.declare_subscriber(f"{BASE}/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
        # a rogue with a valid site certificate, even an operator's, and one as a peer
        rogues = [sessions(client_cfg(d, tls(pki, "op"))),
                  sessions(client_cfg(d, tls(pki, "viewer"), mode="peer"))]
        assert wait_until(lambda: pub.displays() >= 1)
        for r in rogues:
            r.put(f"{BASE}/pose", json.dumps({"rogue": True}))
            r.put(f"{BASE}/view/side", b"\xff\xd8rogue\xff\xd9")
            r.put(f"{BASE}/stats", b"rogue")
        time.sleep(0.3)
        pub.publish_pose(pose(7))
        pub.publish_view("side", b"\xff\xd8box\xff\xd9", FrameMeta(seq=7, capture_ns=1, publish_ns=0,
                                                                    view="side", width=1, height=1))
        assert wait_until(lambda: {k for k, _ in seen} >= {f"{BASE}/pose", f"{BASE}/view/side"})
        time.sleep(0.5)
    assert not [k for k, payload in seen if b"rogue" in payload]
    assert [json.loads(p)["seq"] for k, p in seen if k == f"{BASE}/pose"] == [7]


def test_user_password_identities_and_the_acl_by_user_name(pki, sessions):
    d = daemon_cfg(pki, mtls=False, auth=True)          # server-side TLS; who is who: the user name
    got: list[ControlMessage] = []
    with Publisher(d, BOX, on_control=got.append):
        server_only = tls(pki, None, mtls=False)
        with pytest.raises(ConfigError, match=r"the TLS handshake passes, so the listener refused the "
                                              r"user name or password"):
            open_session(client_cfg(d, server_only, ZenohAuth(user="display-op",
                                                              password_file=str(pki / "bad.pw"))))
        with pytest.raises(ConfigError, match="Unable to connect"):
            open_session(client_cfg(d, server_only))
        viewer = sessions(client_cfg(d, server_only, ZenohAuth(user="viewer", password_file=str(pki / "viewer.pw"))))
        op = sessions(client_cfg(d, server_only, ZenohAuth(user="display-op", password_file=str(pki / "op.pw"))))
        viewer.put(f"{BASE}/control", ControlMessage(name="viewer", eye=(0, 0, 300)).model_dump_json())
        time.sleep(0.3)
        op.put(f"{BASE}/control", ControlMessage(name="op", eye=(0, 0, 300)).model_dump_json())
        assert wait_until(lambda: got)
        time.sleep(0.7)
        assert [m.name for m in got] == ["op"]


def test_watch_connects_with_a_client_certificate_and_an_operator_moves_a_view(pki):
    d = daemon_cfg(pki)
    got: list[ControlMessage] = []
    status = lambda: {"box": BOX, "uptime_s": 1.0, "frames_in": 0, "frames_processed": 0,      # noqa: E731
                      "frames_dropped": 0, "deadline_misses": 0, "degrade_level": 0, "fps": 0.0,
                      "latency": {"median_ms": 0.0, "p99_ms": 0.0}, "stages": {}, "bpe_px": None,
                      "views_missing": {}}
    port = d.listen[0].rsplit(":", 1)[1]
    with Publisher(d, BOX, status=status, on_control=got.append) as pub:
        stop = threading.Event()

        def publish():
            seq = 0
            while not stop.is_set():
                pub.publish_pose(pose(seq))
                seq += 1
                time.sleep(0.05)

        t = threading.Thread(target=publish)
        t.start()
        try:
            out = io.StringIO()
            stats = watch([f"tls/localhost:{port}"], PREFIX, BOX, duration=1.5, status=True,
                          control=ControlMessage(name="top", eye=(0.0, 0.0, 300.0)), out=out,
                          tls=tls(pki, "op"))
        finally:
            stop.set()
            t.join()
    text = out.getvalue()
    assert f"{BASE} is alive" in text and f"status of {BASE}:" in text
    assert [m.name for m in got] == ["top"]
    assert stats[f"{BASE}/pose"].total >= 10
    # the CLI's flags: paths from the shell, the CA from the config for tls/ endpoints
    from appliance.cli.tools import watch_identity

    cfg = parse_config({"zenoh": {"listen": [f"tls/127.0.0.1:{port}"], "tls": {
        "ca": str(pki / "ca.pem"), "cert": str(pki / "box0.pem"), "key": str(pki / "box0.key")}}})
    args = Namespace(tls_ca=None, tls_cert=str(pki / "viewer.pem"), tls_key=str(pki / "viewer.key"),
                     user=None, password_file=None)
    t_, a_ = watch_identity(args, cfg, [f"tls/localhost:{port}"])
    assert t_ == tls(pki, "viewer") and not a_.enabled


def test_a_secured_daemon_without_clients_keeps_no_plain_port(pki):
    from appliance.publish import security

    d = daemon_cfg(pki)

    doc = {"listen": {"endpoints": list(d.listen)}, "connect": {"endpoints": []}}
    security.apply(doc, d, None, BASE)
    assert doc["transport"]["link"]["protocols"] == ["tls"]
    assert doc["transport"]["link"]["tls"]["enable_mtls"] is True
    assert doc["access_control"]["default_permission"] == "deny"
    assert describe(d) == ("mutual TLS, access control (1 operator, displays: any authenticated)")


def _cfg(**kw) -> Zenoh:
    return Zenoh(**{"mode": "peer", "listen": ["tls/127.0.0.1:7447"], "prefix": PREFIX, **kw})


def bad_configs(pki: Path) -> list[tuple[str, Zenoh, str]]:
    ca, box_pem, box_key = str(pki / "ca.pem"), str(pki / "box0.pem"), str(pki / "box0.key")
    full = ZenohTls(ca=ca, cert=box_pem, key=box_key)
    return [
        ("tls endpoint, no [zenoh.tls]", _cfg(),
         f"zenoh.listen: 'tls/127.0.0.1:7447' is a TLS endpoint but [zenoh.tls] is empty: set "
         f"zenoh.tls.ca, zenoh.tls.cert and zenoh.tls.key {GUIDE}"),
        ("tcp beside tls", _cfg(listen=["tls/127.0.0.1:7447", "tcp/0.0.0.0:7448"], tls=full),
         "zenoh.listen: 'tcp/0.0.0.0:7448' is not TLS while [zenoh.tls] is set: a plain link beside "
         "TLS is a way around it; use tls/0.0.0.0:7448"),
        ("mtls without ca", _cfg(tls=ZenohTls(cert=box_pem, key=box_key)),
         "zenoh.tls.ca: empty: the site CA's certificate (PEM) is needed, mutual TLS checks every "
         "client certificate against it; set zenoh.tls.ca (or zenoh.tls.mtls = false for server-only "
         "TLS on a listener)"),
        ("listener without key", _cfg(tls=ZenohTls(ca=ca, cert=box_pem)),
         "zenoh.tls.key: empty: this node's private key (PEM) is needed, a TLS listener shows it to "
         "every node that connects; set zenoh.tls.cert and zenoh.tls.key"),
        ("connector without ca", _cfg(mode="client", listen=[], connect=["tls/localhost:7447"],
                                      tls=ZenohTls(mtls=False, cert=box_pem)),
         "zenoh.tls.ca: empty: the site CA's certificate (PEM) is needed, a connector trusts only "
         "public WebPKI roots without it and refuses the site's router; set zenoh.tls.ca"),
        ("missing file", _cfg(tls=full.model_copy(update={"key": str(pki / "nope.key")})),
         f"zenoh.tls.key: {pki / 'nope.key'} does not exist or is not a file"),
        ("key is a certificate", _cfg(tls=full.model_copy(update={"key": box_pem})),
         f"zenoh.tls.key: {box_pem} is not a private key (PEM, -----BEGIN PRIVATE KEY-----)"),
        ("cert is a key", _cfg(tls=full.model_copy(update={"cert": box_key})),
         f"zenoh.tls.cert: {box_key} is not a certificate (PEM, -----BEGIN CERTIFICATE-----)"),
        ("credential outside systemd", _cfg(tls=full.model_copy(update={"key": "credential:box0.key"})),
         "zenoh.tls.key: 'credential:box0.key' is a systemd credential, but $CREDENTIALS_DIRECTORY is "
         "not set: run under the unit with LoadCredential=box0.key:/etc/easyvis/tls/box0.key, or give "
         "a path"),
        ("acl without identities", _cfg(tls=full.model_copy(update={"mtls": False}),
                                        acl=ZenohAcl(enabled=True, operators=["display-op"])),
         "zenoh.acl: enabled, but no connecting node has an identity: the rules would match nobody and "
         "every display would be refused without a word; set zenoh.tls.mtls = true (common names) or "
         "zenoh.auth.users_file (user names)"),
        ("acl on a client", _cfg(mode="client", listen=[], connect=["tls/localhost:7447"], tls=full,
                                 acl=ZenohAcl(enabled=True)),
         "zenoh.acl: this daemon is a client (mode 'client'): everything reaches it through the "
         "router, and it sees only the router's identity; the rules belong on the router. Set "
         "zenoh.acl.enabled = false here"),
        ("user without password", _cfg(mode="client", listen=[], connect=["tls/localhost:7447"],
                                       tls=full, auth=ZenohAuth(user="box0")),
         "zenoh.auth.password_file: empty while zenoh.auth.user is set: a node that connects gives both "
         "(the password as a file, e.g. credential:zenoh-password)"),
        ("users file on a client", _cfg(mode="client", listen=[], connect=["tls/localhost:7447"], tls=full,
                                        auth=ZenohAuth(users_file=str(pki / "users.txt"))),
         "zenoh.auth.users_file: set, but this node listens nowhere (mode 'client', zenoh.listen "
         "[]): the accounts are for nodes that connect to a listener; set it on the "
         "router, or drop it"),
    ]


def test_bad_security_config_is_an_exact_error(pki, monkeypatch):
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    for what, cfg, message in bad_configs(pki):
        with pytest.raises(ConfigError) as err:
            zenoh_config(cfg, base=BASE)
        assert str(err.value) == message, what
    (pki / "broken-users.txt").write_text("display-op:x\nviewer\n")
    cfg = _cfg(tls=ZenohTls(ca=str(pki / "ca.pem"), cert=str(pki / "box0.pem"), key=str(pki / "box0.key")),
               auth=ZenohAuth(users_file=str(pki / "broken-users.txt")))
    with pytest.raises(ConfigError, match=r"^zenoh.auth.users_file: .*broken-users.txt line 2: not user:password$"):
        zenoh_config(cfg, base=BASE)


def test_credentials_come_from_systemd_and_relative_paths_from_the_config(pki, tmp_path, monkeypatch, caplog):
    creds = tmp_path / "creds"
    creds.mkdir()
    shutil.copy(pki / "box0.key", creds / "box0.key")
    os.chmod(creds / "box0.key", 0o644)                  # readable by others: said, not refused
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    toml = tmp_path / "box.toml"
    shutil.copy(pki / "ca.pem", tmp_path / "ca.pem")
    shutil.copy(pki / "box0.pem", tmp_path / "box0.pem")
    toml.write_text('[zenoh]\nlisten = ["tls/127.0.0.1:7447"]\n'
                    '[zenoh.tls]\nca = "ca.pem"\ncert = "box0.pem"\nkey = "credential:box0.key"\n')
    from appliance.config import load_config

    cfg = load_config(toml)
    with caplog.at_level(logging.WARNING):
        zenoh_config(cfg.zenoh, cfg.resolve, BASE)
    assert f"zenoh.tls.key: {creds / 'box0.key'} can be read by other users (mode 644)" in caplog.text
    with pytest.raises(ConfigError, match=r"zenoh.tls.nope: unknown key; allowed here: ca, cert, key, mtls"):
        from appliance.config import parse_config as parse

        parse({"zenoh": {"tls": {"nope": 1}}}, "box.toml")


def test_listening_beyond_loopback_without_tls_is_said(pki, caplog):
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tcp/[::1]:7447") and is_loopback("tcp/localhost:1")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tcp/[::]:7447")
    assert not is_loopback("tcp/192.168.1.20:7447") and not is_loopback("tcp/box0.local:7447")
    assert exposure(Zenoh()) == ""
    assert exposure(_cfg(tls=ZenohTls(ca="x", cert="y", key="z"), listen=["tls/0.0.0.0:7447"])) == ""
    text = exposure(Zenoh(listen=["tcp/0.0.0.0:7447"]))
    assert text.startswith("zenoh: listens on tcp/0.0.0.0:7447 without TLS: anyone on that network can "
                           "read the views and poses, move and add viewpoints, and publish poses")
    assert "set [zenoh.tls]" in text and "zenoh.insecure = true" in text
    assert "connects to tcp/10.0.0.2:7447" in exposure(Zenoh(mode="client", listen=[], connect=["tcp/10.0.0.2:7447"]))
    # the journal says it at start: a warning, or a note when zenoh.insecure says it is meant
    # (a non-routable TEST-NET address is not opened here: the warning comes before the session)
    with caplog.at_level(logging.INFO, "appliance.publish.publisher"):
        for insecure in (False, True):
            with pytest.raises(ConfigError):
                Publisher(Zenoh(listen=["tcp/192.0.2.1:7447"], insecure=insecure, prefix=PREFIX), BOX)
    levels = [r.levelno for r in caplog.records if "without TLS" in r.getMessage()]
    assert levels == [logging.WARNING, logging.INFO]


def test_doctor_says_how_the_network_is_secured(pki, tmp_path):
    from appliance.tools.doctor.checks import FAIL, PASS, WARN
    from appliance.tools.doctor.system import _security

    def check(zenoh: dict):
        return _security(parse_config({"zenoh": zenoh}))

    c = check({})
    assert (c.status, c.detail) == (PASS, "loopback only, so reachable from this host alone (no TLS, "
                                          "no authentication, no access control)")
    c = check({"listen": ["tcp/0.0.0.0:7447"]})
    assert c.status == WARN and c.detail.startswith("listens on tcp/0.0.0.0:7447 without TLS: anyone")
    assert c.fix.startswith("set [zenoh.tls] and [zenoh.acl]")
    c = check({"listen": ["tcp/0.0.0.0:7447"], "insecure": True})
    assert (c.status, c.detail) == (PASS, "zenoh: listens on tcp/0.0.0.0:7447 without TLS, as "
                                          "zenoh.insecure = true says is meant")
    box = {"ca": str(pki / "ca.pem"), "cert": str(pki / "box0.pem"), "key": str(pki / "box0.key")}
    # the test certificates are good for 2 days: a warning 30 days ahead
    c = check({"listen": ["tls/0.0.0.0:7447"], "tls": box,
               "acl": {"enabled": True, "operators": ["display-op"]}})
    assert c.status == WARN, c
    assert c.detail == ("mutual TLS, access control (1 operator, displays: any authenticated): "
                        "zenoh.tls.cert expires in 1 day; zenoh.tls.ca expires in 1 day")
    c = check({"listen": ["tls/0.0.0.0:7447"], "tls": {**box, "mtls": False}})
    assert c.status == WARN and "any node that reaches tls/0.0.0.0:7447 may connect" in c.detail
    c = check({"listen": ["tls/0.0.0.0:7447"], "tls": box})
    assert "any node with a site certificate or account may move viewpoints" in c.detail
    c = check({"listen": ["tls/0.0.0.0:7447"], "tls": {**box, "key": str(pki / "nope.key")}})
    assert c.status == FAIL and c.detail == f"zenoh.tls.key: {pki / 'nope.key'} does not exist or is not a file"
