"""A site's certificates for the operating-room network: one CA, a certificate per box, router
and display (``appliance certs``), made with the ``cryptography`` library.

What Zenoh's TLS (rustls, webpki) takes, as checked on loopback (notes/zenoh-security.md):

- EC P-256 keys, written as unencrypted PKCS#8 PEM (``-----BEGIN PRIVATE KEY-----``, what
  ``zenoh.tls.key`` reads), mode 0600;
- the CA: ``basicConstraints`` critical CA:TRUE (path length 0: it signs leaves only) and
  ``keyUsage`` keyCertSign, cRLSign;
- every leaf: CA:FALSE, ``keyUsage`` digitalSignature and ``extendedKeyUsage`` serverAuth *and*
  clientAuth: with mutual TLS a box is the server to its displays and a client of the router,
  a display the client of a box and, behind a router, of it;
- a server (box, router) names in ``subjectAltName`` every name and address the others dial
  (webpki checks the SAN, not the CN), so ``localhost`` and ``127.0.0.1`` as well, for doctor and
  the display on the box itself; its subject CN is its identity in the access control
  (``cert_common_names``), as a display's CN is.

The CA's key signs every certificate of the site: keep it off the boxes (``--dir`` on an
offline machine), copy each box only ``ca.pem``, its own ``<name>.pem`` and ``<name>.key``.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from appliance.errors import ApplianceError

CA_DAYS = 3650          # a site CA outlives its boxes; doctor warns 30 days before it ends
LEAF_DAYS = 825         # the longest a browser still trusts a leaf: renewals stay a routine
BACKDATE = dt.timedelta(minutes=5)   # a display whose clock is a little behind still accepts it
KINDS = ("box", "router", "display")


@dataclass(frozen=True)
class Issued:
    """What ``issue`` wrote: the certificate and key paths, the subject CN, SANs, expiry."""

    cert: Path
    key: Path
    common_name: str
    san: tuple[str, ...]
    not_after: dt.datetime


def _x509():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - a dependency of the project
        raise ApplianceError("appliance certs needs the cryptography package: "
                             ".venv/bin/pip install cryptography (it is in pyproject.toml)") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _check_name(name: str, what: str) -> str:
    if not name or name != name.strip() or any(c in name for c in "/\\:*?\"<>| ") or name.startswith("."):
        raise ApplianceError(f"{what} {name!r}: one word (letters, digits, '-', '_', '.'); it names "
                             f"the files and is the certificate's common name")
    return name


def _write(path: Path, data: bytes, mode: int, force: bool) -> None:
    if path.exists() and not force:
        raise ApplianceError(f"{path} exists: a new key would invalidate what it signed or what "
                             f"trusts it; choose another --dir or name, or pass --force")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.write(fd, data)
        os.fchmod(fd, mode)         # the umask does not loosen or tighten it
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _key_pem(key) -> bytes:
    _, _, serialization, *_ = _x509()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_ca(directory: str | os.PathLike, name: str = "site-ca", days: int = CA_DAYS,
            force: bool = False) -> Issued:
    """A site CA: ``<dir>/ca.pem`` (copy it to every box and display) and ``<dir>/ca.key``
    (keep it off the network)."""
    x509, hashes, serialization, ec, _, NameOID = _x509()
    _check_name(name, "CA name")
    if days < 1:
        raise ApplianceError(f"--days {days}: a certificate must be good for at least a day")
    d = Path(directory)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.timezone.utc)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=True, crl_sign=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    _write(d / "ca.key", _key_pem(key), 0o600, force)
    _write(d / "ca.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644, force)
    return Issued(d / "ca.pem", d / "ca.key", name, (), cert.not_valid_after_utc)


def _load_ca(d: Path):
    x509, _, serialization, *_ = _x509()
    pem, key = d / "ca.pem", d / "ca.key"
    for p in (pem, key):
        if not p.is_file():
            raise ApplianceError(f"{p}: no site CA in {d}; make one first: appliance certs ca --dir {d}")
    try:
        cert = x509.load_pem_x509_certificate(pem.read_bytes())
        ca_key = serialization.load_pem_private_key(key.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise ApplianceError(f"{d}: ca.pem / ca.key cannot be read as a certificate and its "
                             f"unencrypted key ({exc})") from None
    if cert.public_key().public_numbers() != ca_key.public_key().public_numbers():
        raise ApplianceError(f"{d}: ca.key is not the key of ca.pem")
    return cert, ca_key


def issue(directory: str | os.PathLike, kind: str, name: str, dns: list[str] = (),
          ips: list[str] = (), days: int = LEAF_DAYS, force: bool = False) -> Issued:
    """``<dir>/<name>.pem`` and ``<name>.key`` signed by the CA in ``<dir>``: CN ``name``,
    serverAuth + clientAuth. A box or router also names ``name``, ``localhost``, 127.0.0.1
    and ``dns`` / ``ips`` in its subjectAltName (what displays dial); a display ``name``."""
    x509, hashes, serialization, ec, EKU, NameOID = _x509()
    if kind not in KINDS:
        raise ApplianceError(f"{kind!r}: a certificate is for one of {', '.join(KINDS)}")
    _check_name(name, f"{kind} name")
    if days < 1:
        raise ApplianceError(f"--days {days}: a certificate must be good for at least a day")
    d = Path(directory)
    ca_cert, ca_key = _load_ca(d)
    names = [name, *dns]
    addresses = []
    for ip in ips:
        try:
            addresses.append(ipaddress.ip_address(ip))
        except ValueError:
            raise ApplianceError(f"--ip {ip!r}: not an IP address (a host name goes in --dns)") from None
    for host in dns:
        _check_name(host, "--dns")
    if kind != "display":
        names.append("localhost")
        addresses.append(ipaddress.ip_address("127.0.0.1"))
    names = list(dict.fromkeys(names))
    addresses = list(dict.fromkeys(addresses))
    now = dt.datetime.now(dt.timezone.utc)
    end = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    key = ec.generate_private_key(ec.SECP256R1())
    san = [x509.DNSName(n) for n in names] + [x509.IPAddress(a) for a in addresses]
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False, crl_sign=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write(d / f"{name}.key", _key_pem(key), 0o600, force)
    _write(d / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644, force)
    shown = tuple([f"DNS:{n}" for n in names] + [f"IP:{a}" for a in addresses])
    return Issued(d / f"{name}.pem", d / f"{name}.key", name, shown, cert.not_valid_after_utc)


def describe(issued: Issued) -> str:
    """One line for the command's output."""
    san = f", subjectAltName {', '.join(issued.san)}" if issued.san else ""
    return (f"wrote {issued.cert} and {issued.key} (CN {issued.common_name}{san}; good until "
            f"{issued.not_after:%Y-%m-%d})")
