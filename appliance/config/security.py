"""The operating-room network's security keys under ``[zenoh]``: TLS and mutual TLS, Zenoh's
user/password authentication, and its access control (who may view, who may move viewpoints).

A path here is relative to the config file's folder, absolute, or ``credential:NAME``: the
file ``NAME`` in ``$CREDENTIALS_DIRECTORY``, where systemd puts what the unit's
``LoadCredential=NAME:/etc/easyvis/tls/box0.key`` names (readable only by the service).
``appliance/publish/security.py`` turns these into Zenoh's config and checks them at start.
"""
from __future__ import annotations

from pydantic import Field, field_validator

from appliance.config.base import Strict

CREDENTIAL = "credential:"


class ZenohTls(Strict):
    ca: str = Field("", description=(
        "the site CA's certificate (PEM): the listener accepts only client certificates it signed "
        "(mTLS), the connector only a router or peer certificate it signed; a path, or "
        "credential:NAME"))
    cert: str = Field("", description=(
        "this node's certificate (PEM), signed by ca; its subject CN is its identity in "
        "zenoh.acl, its subjectAltName must hold the name or address the displays dial, and its "
        "extendedKeyUsage serverAuth and clientAuth"))
    key: str = Field("", description=(
        "this node's private key (PEM, PKCS#8); best credential:NAME (systemd LoadCredential=), "
        "so that only the service can read it"))
    mtls: bool = Field(True, description=(
        "mutual TLS: every node that connects must show a certificate signed by ca, and this node "
        "shows cert when it connects; false: the link is encrypted but nodes are anonymous "
        "(unless zenoh.auth)"))

    @property
    def enabled(self) -> bool:
        return bool(self.ca or self.cert or self.key)


class ZenohAuth(Strict):
    users_file: str = Field("", description=(
        "the listener's accounts: one user:password a line, plaintext (Zenoh's usrpwd dictionary), "
        "so keep it a credential:NAME; a node that connects must give one of them"))
    user: str = Field("", description=(
        "the user name this node gives when it connects (to a router, or a peer in connect)"))
    password_file: str = Field("", description=(
        "a file whose first line is user's password (credential:NAME); never the password itself "
        "in the config"))

    @property
    def enabled(self) -> bool:
        return bool(self.users_file or self.user or self.password_file)


class ZenohAcl(Strict):
    enabled: bool = Field(False, description=(
        "Zenoh access control on this daemon's listener, deny by default: displays may subscribe to "
        "views, pose, stats and session and ask status; operators may also put control; nobody may "
        "put anything else under <prefix>/<box>. Needs identities: zenoh.tls.mtls or "
        "zenoh.auth.users_file"))
    operators: list[str] = Field([], description=(
        "who may put <prefix>/<box>/control (move or add viewpoints) and session/control (start "
        "and stop a training session): certificate common names (mTLS) or user names "
        "(user/password); an operator may view as well"))
    displays: list[str] = Field([], description=(
        "who may subscribe to the views, pose, stats and session and query status, by common name "
        "or user name; empty: every node that got through TLS or user/password"))

    @field_validator("operators", "displays")
    @classmethod
    def _names(cls, v: list[str]) -> list[str]:
        for name in v:
            if not name.strip() or name != name.strip():
                raise ValueError(f"{name!r}: a common name or user name, not empty, without "
                                 f"leading or trailing spaces")
        return v
