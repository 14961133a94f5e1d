"""Who may do what on the display: viewers see, operators may also move the viewpoint.

Tokens come from the config (``display.viewer_token``, ``display.operator_token``) or, when
those are empty, from files in ``$CREDENTIALS_DIRECTORY`` (systemd ``LoadCredential=``), so
a secret need not sit in a config file that ``appliance doctor`` and backups read.
"""
from __future__ import annotations

import hmac
import os
from dataclasses import dataclass
from pathlib import Path

from appliance.config.display import Display
from appliance.errors import ConfigError

VIEWER, OPERATOR = "viewer", "operator"


@dataclass(frozen=True)
class Access:
    """The two tokens, resolved; an empty one: viewers need none / nobody is operator."""

    viewer_token: str = ""
    operator_token: str = ""

    @classmethod
    def from_config(cls, cfg: Display, env: dict[str, str] | None = None) -> Access:
        env = os.environ if env is None else env
        return cls(_secret(cfg.viewer_token.get_secret_value(), cfg.viewer_credential, "viewer", env),
                   _secret(cfg.operator_token.get_secret_value(), cfg.operator_credential, "operator", env))

    def role(self, token: str) -> str | None:
        """The role ``token`` gives: operator, viewer, or None (refused)."""
        if self.operator_token and _same(token, self.operator_token):
            return OPERATOR
        if not self.viewer_token or _same(token, self.viewer_token):
            return VIEWER
        return None

    def describe(self) -> str:
        viewers = "a viewer token" if self.viewer_token else "no token"
        ops = "the operator token" if self.operator_token else "nobody (no operator token set)"
        return f"viewers need {viewers}; the viewpoint may be moved by {ops}"


def _same(a: str, b: str) -> bool:
    return hmac.compare_digest(a.encode(), b.encode())


def _secret(value: str, credential: str, what: str, env) -> str:
    if value:
        return value
    folder = env.get("CREDENTIALS_DIRECTORY", "")
    if not folder or not credential:
        return ""
    path = Path(folder) / credential
    if not path.is_file():
        return ""
    try:
        text = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"display: the {what} token credential {path} cannot be read: {exc}") from None
    if 0 < len(text) < 8:
        raise ConfigError(f"display: the {what} token in {path} has {len(text)} characters; "
                          f"give at least 8")
    return text
