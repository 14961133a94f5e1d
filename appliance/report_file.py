"""Where the benchmark and evaluation commands write their JSON reports (``--out``).

The path is checked before the run, so a long run (a soak, a whole dataset) does not end in a
report that cannot be written; its folder is made if missing. Errors name the path and what to do.
"""
from __future__ import annotations

from pathlib import Path

from appliance.errors import ApplianceError


def prepare(path: str | Path | None, what: str = "report", example: str = "report.json") -> Path | None:
    """Make ``path``'s folder and check the file can be written; None passes through. ``what``
    the file is, and an ``example`` name, for the errors."""
    if not path:
        return None
    p = Path(path)
    if p.is_dir():
        raise ApplianceError(f"--out {p}: is a folder; name a file, e.g. {p / example}")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        existed = p.exists()
        with p.open("a"):
            pass
        if not existed:
            p.unlink()
    except OSError as exc:
        raise ApplianceError(f"--out {p}: cannot write the {what} there ({exc.strerror}); "
                             "name a file in a writable folder") from None
    return p


def write(path: str | Path, text: str) -> None:
    """Write the report; an OSError becomes an ApplianceError naming the path."""
    try:
        Path(path).write_text(text)
    except OSError as exc:
        raise ApplianceError(f"--out {path}: cannot write the report ({exc.strerror}); "
                             "its results are printed above") from None
    print(f"wrote {path}")
