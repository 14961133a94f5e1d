"""TOML files: reading one the user named (every way it can fail is one clear error), and
the one writer (tomli-w) for the files we write, rigs and recorded configs."""
from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path

import tomli_w

from appliance.errors import ApplianceError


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


_NUMBER = r"(?:[-+]?(?:inf|nan)|-?[0-9][0-9_.eE+-]*|true|false)"
# an array whose items are all numbers, which tomli-w writes one item a line
_NUMBER_ARRAY = re.compile(r"\[\n(?:[ ]+" + _NUMBER + r",\n)+[ ]*\]")


def dumps_toml(data: dict) -> str:
    """``data`` (nested dicts of scalars, lists and lists of tables) as TOML; arrays of numbers
    on one line, so a matrix reads as one row a line."""
    text = tomli_w.dumps(data)
    return _NUMBER_ARRAY.sub(lambda m: "[" + ", ".join(re.findall(_NUMBER, m.group(0))) + "]", text)


def write_toml(path: str | Path, data: dict, comment: str = "") -> None:
    """Write ``data`` to ``path`` atomically (a crash leaves the old file or the new, never half),
    under ``comment`` (each line made a ``#`` line)."""
    path = Path(path)
    head = "".join(f"# {line}".rstrip() + "\n" for line in comment.splitlines())
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(head + dumps_toml(data))
    os.replace(tmp, path)
