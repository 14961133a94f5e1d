"""The operating-room display gateway (``appliance display``): where it listens, who may do what."""
from __future__ import annotations

import ipaddress

from pydantic import Field, SecretStr, field_validator, model_validator

from appliance.config.base import Strict


class Display(Strict):
    host: str = Field("127.0.0.1", description=(
        "address the web page is served on; 127.0.0.1 keeps it on this machine. An operating-room "
        "network needs the box's address (or 0.0.0.0) and, for the operator token, TLS"))
    port: int = Field(8090, ge=1, le=65535, description="TCP port of the web page")
    connect: list[str] = Field([], description=(
        "the daemon's Zenoh endpoints, e.g. [\"tcp/127.0.0.1:7447\"]; empty: the config's "
        "zenoh.listen (wildcard hosts as loopback), or zenoh.connect for a daemon that is a client"))
    tls_certificate: str = Field("", description=(
        "PEM certificate (chain) to serve HTTPS and WSS; empty: plain HTTP. Relative to the config file"))
    tls_private_key: str = Field("", description="PEM private key of tls_certificate")
    viewer_token: SecretStr = Field(SecretStr(""), description=(
        "token a browser must present to see the box (at least 8 characters); empty: anyone who "
        "reaches the page may watch (also empty when the credential below is absent)"))
    operator_token: SecretStr = Field(SecretStr(""), description=(
        "token (password) that lets a browser also move the viewpoint (at least 8 characters); "
        "empty and no credential: nobody may move it"))
    viewer_credential: str = Field("display-viewer-token", description=(
        "file in $CREDENTIALS_DIRECTORY (systemd LoadCredential=) read as viewer_token when that is empty"))
    operator_credential: str = Field("display-operator-token", description=(
        "file in $CREDENTIALS_DIRECTORY read as operator_token when that is empty"))
    control_rate_hz: float = Field(8.0, gt=0, le=60, description=(
        "at most this many viewpoint moves a second go to the daemon per box, whatever the browsers "
        "send; the newest move waiting is sent at the next slot, so a drag ends where it was let go. "
        "Held under zenoh.control_rate_hz, beyond which the daemon refuses a source's moves"))
    no_signal_ms: int = Field(600, ge=100, le=5000, description=(
        "a view with no new frame for this long is shown as \"no signal since HH:MM:SS\"; above the "
        "slowest frame interval (the daemon at its highest degrade level renders every second frame set)"))
    floor_z_mm: float = Field(0.0, description=(
        "height of the box floor in the rig frame, mm (0: the calibration board lay on the floor); "
        "the page shows each jaw tip's height above it"))
    max_clients: int = Field(32, ge=1, le=1024, description="browsers connected at once; more are refused")

    @field_validator("host")
    @classmethod
    def _address(cls, v: str) -> str:
        try:
            ipaddress.ip_address(v)
        except ValueError:
            if v != "localhost":
                raise ValueError(f"{v!r} is not an IP address: give one, e.g. 127.0.0.1, 0.0.0.0 or "
                                 f"the box's address on the operating-room network") from None
        return v

    @field_validator("viewer_token", "operator_token")
    @classmethod
    def _long_enough(cls, v: SecretStr) -> SecretStr:
        if 0 < len(v.get_secret_value()) < 8:
            raise ValueError("a token needs at least 8 characters (empty: see the key's description)")
        return v

    @model_validator(mode="after")
    def _tls_pair(self) -> Display:
        if bool(self.tls_certificate) != bool(self.tls_private_key):
            raise ValueError("tls_certificate and tls_private_key go together: give both or neither")
        return self
