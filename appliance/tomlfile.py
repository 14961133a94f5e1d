"""Reading a TOML file the user named: every way it can fail is one clear error."""
from __future__ import annotations

import tomllib
from pathlib import Path

from .errors import ApplianceError


def read_toml(path: str | Path, error: type[ApplianceError], what: str, fix: str) -> dict:
    """The TOML document at ``path``; else ``error`` naming the file, the ``what`` it should
    be ("config file") and, when it is missing, the ``fix``."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: {what} not found{fix}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not a {what}; name the .toml file in it") from None
    except PermissionError:
        raise error(f"{path}: cannot read the {what} (permission denied); make it readable by "
                    f"the user the appliance runs as") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
