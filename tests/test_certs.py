"""appliance certs: the certificates it makes carry a real mutual-TLS session between a daemon
and a display on 127.0.0.1 (the access control by their common names), and doctor warns of one
about to expire. `run` refuses to listen beyond loopback without TLS."""
from __future__ import annotations

import re
import time

import pytest

from appliance.cli import main
from appliance.config import parse_config
from appliance.config.models import Zenoh
from appliance.config.security import ZenohAcl, ZenohTls
from appliance.errors import ConfigError, StartError
from appliance.publish.publisher import Publisher, open_session
from appliance.publish.schema import ControlMessage
from appliance.tools.certs import issue, make_ca
from test_security import BASE, BOX, PREFIX, client_cfg, free_port, pose, wait_until


def _tls(d, who: str) -> ZenohTls:
    return ZenohTls(ca=str(d / "ca.pem"), cert=str(d / f"{who}.pem"), key=str(d / f"{who}.key"))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A site CA with box0, display-op and viewer; a rogue display-op from another CA."""
    d = tmp_path_factory.mktemp("site")
    assert main(["certs", "ca", "--dir", str(d)]) == 0
    assert main(["certs", "box", "box0", "--dir", str(d), "--ip", "192.0.2.7"]) == 0
    assert main(["certs", "display", "display-op", "--dir", str(d)]) == 0
    issue(d, "display", "viewer")
    other = d / "other"
    make_ca(other)
    issue(other, "display", "display-op")
    return d


def test_the_files_are_what_zenoh_takes(site):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    for name in ("ca", "box0", "display-op"):
        key = (site / f"{name}.key").read_text()
        assert key.startswith("-----BEGIN PRIVATE KEY-----")       # PKCS#8, what zenoh.tls.key reads
        assert (site / f"{name}.key").stat().st_mode & 0o777 == 0o600
    box = x509.load_pem_x509_certificate((site / "box0.pem").read_bytes())
    assert isinstance(box.public_key(), ec.EllipticCurvePublicKey) and box.public_key().curve.name == "secp256r1"
    eku = box.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    san = box.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["box0", "localhost"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["192.0.2.7", "127.0.0.1"]
    ca = x509.load_pem_x509_certificate((site / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert box.issuer == ca.subject
    assert main(["certs", "box", "box0", "--dir", str(site)]) == 2        # no silent overwrite
    assert main(["certs", "display", "x", "--dir", str(site / "nowhere")]) == 2


def test_its_certificates_carry_mutual_tls_and_the_acl(site):
    d = Zenoh(mode="peer", listen=[f"tls/127.0.0.1:{free_port()}"], prefix=PREFIX, tls=_tls(site, "box0"),
              acl=ZenohAcl(enabled=True, operators=["display-op"]))
    got: list[ControlMessage] = []
    opened = []
    try:
        with Publisher(d, BOX, on_control=got.append) as pub:
            with pytest.raises(ConfigError, match="refuses this node's certificate"):
                open_session(client_cfg(d, ZenohTls(ca=str(site / "ca.pem"),
                                                     cert=str(site / "other" / "display-op.pem"),
                                                     key=str(site / "other" / "display-op.key"))))
            viewer = open_session(client_cfg(d, _tls(site, "viewer")))
            op = open_session(client_cfg(d, _tls(site, "display-op")))
            opened += [viewer, op]
            poses: list[bytes] = []
            viewer.declare_subscriber(f"{BASE}/pose", lambda s: poses.append(s.payload.to_bytes()))
            assert wait_until(lambda: {ln.auth_identifier for ln in pub.session.info.links()}
                              >= {"viewer", "display-op"})
            assert wait_until(lambda: pub.displays() >= 1)
            pub.publish_pose(pose(3))
            assert wait_until(lambda: poses)
            viewer.put(f"{BASE}/control", ControlMessage(name="viewer", eye=(0, 0, 300)).model_dump_json())
            time.sleep(0.3)
            op.put(f"{BASE}/control", ControlMessage(name="op", eye=(0, 0, 300)).model_dump_json())
            assert wait_until(lambda: got)
            time.sleep(0.5)
            assert [m.name for m in got] == ["op"]
    finally:
        for s in opened:
            s.close()


def test_doctor_warns_of_a_certificate_made_to_expire_in_10_days(site, tmp_path):
    from appliance.tools.doctor.checks import WARN
    from appliance.tools.doctor.system import _security

    for name in ("ca.pem", "ca.key"):
        (tmp_path / name).write_bytes((site / name).read_bytes())
    assert main(["certs", "box", "box1", "--dir", str(tmp_path), "--days", "10"]) == 0
    cfg = parse_config({"zenoh": {"listen": ["tls/0.0.0.0:7447"], "acl": {"enabled": True, "operators": ["display-op"]},
                                  "tls": {"ca": str(tmp_path / "ca.pem"), "cert": str(tmp_path / "box1.pem"),
                                          "key": str(tmp_path / "box1.key")}}})
    c = _security(cfg)
    assert c.status == WARN, c
    assert re.search(r": zenoh.tls.cert expires in (9|10) days$", c.detail), c.detail
    assert c.data["cert_days_left"] in (9, 10) and c.data["ca_days_left"] > 3000
    assert c.fix == "issue a new certificate from the site CA and restart the service"


def test_run_refuses_to_listen_beyond_loopback_without_tls(tmp_path, capsys):
    from appliance.service.daemon import refuse_open_network

    toml = tmp_path / "box.toml"
    toml.write_text('[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\n')
    assert main(["run", "--config", str(toml), "--duration", "1"]) == 78 == StartError.exit_code
    err = capsys.readouterr().err
    assert err.startswith("appliance: error: refusing to start: listens on tcp/0.0.0.0:7447 without TLS: "
                          "anyone on that network can read the views and poses"), err
    assert "set [zenoh.tls] with tls/ endpoints and [zenoh.acl]" in err and "zenoh.insecure = true" in err
    client = parse_config({"zenoh": {"mode": "client", "listen": [], "connect": ["tcp/10.1.2.3:7447"]}})
    with pytest.raises(StartError, match=r"^refusing to start: connects to tcp/10.1.2.3:7447 without TLS"):
        refuse_open_network(client)
    # said to be meant, on loopback, or over TLS: no refusal
    refuse_open_network(parse_config({"zenoh": {"listen": ["tcp/0.0.0.0:7447"], "insecure": True}}))
    refuse_open_network(parse_config({}))
    refuse_open_network(parse_config({"zenoh": {"listen": ["tls/0.0.0.0:7447"],
                                                "tls": {"ca": "a", "cert": "b", "key": "c"}}}))
