"""Logging setup: the systemd journal with structured fields when there is one, else readable stderr.

Structured fields ride on a record's ``extra`` as upper-case names, which is
what journald indexes (``journalctl -u easyvis-appliance CAMERA=cam2``)::

    log.warning("camera lost", extra=fields(camera="cam2", frame=1041))

On stderr the same fields are appended as ``[camera=cam2 frame=1041]``.
"""
from __future__ import annotations

import logging
import os
import re
import sys
import threading
import time
from typing import Callable, TextIO

JOURNAL_SOCKET = "/run/systemd/journal/socket"
IDENTIFIER = "easyvis-appliance"
_FIELD = re.compile(r"^[A-Z][A-Z0-9_]*$")
# Fields the logging module itself puts on a record, which look like journal names but are not ours.
_RESERVED = {"MESSAGE_ID"}


def fields(**values: object) -> dict[str, object]:
    """``fields(camera="cam2", frame=12)`` -> ``{"CAMERA": "cam2", "FRAME": 12}`` for ``extra=``."""
    out = {}
    for key, value in values.items():
        name = key.upper()
        if not _FIELD.match(name):
            raise ValueError(f"log field {key!r} is not a valid journal field name "
                             f"(letters, digits, underscore; not starting with a digit)")
        out[name] = value
    return out


def record_fields(record: logging.LogRecord) -> dict[str, object]:
    """The structured fields carried by a record (upper-case attributes)."""
    return {k: v for k, v in record.__dict__.items() if _FIELD.match(k) and k not in _RESERVED}


class ReadableFormatter(logging.Formatter):
    """``2025-01-31 12:00:00,123 WARNING drivers.v4l2: camera lost [camera=cam2 frame=12]``."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        extra = record_fields(record)
        if extra:
            tail = " ".join(f"{k.lower()}={v}" for k, v in extra.items())
            # Keep a traceback below the fields, not after them.
            head, nl, rest = text.partition("\n")
            text = f"{head} [{tail}]{nl}{rest}"
        return text


class _Ours:
    """Marks the handler installed here, so setup_logging can be called again without doubling."""


def setup_logging(level: int | str = "INFO", target: str = "auto", stream: TextIO | None = None,
                  identifier: str = IDENTIFIER, journal_socket: str = JOURNAL_SOCKET,
                  sender: Callable[..., None] | None = None) -> str:
    """Configure the root logger with one handler; returns "journal" or "stderr".

    target: "auto" (journal if `journal_socket` exists and systemd-python
      imports), "journal" or "stderr".
    sender: the journal's send function (default systemd.journal.send).
    """
    if target not in ("auto", "journal", "stderr"):
        raise ValueError(f"log target {target!r} is not auto, journal or stderr")
    handler: logging.Handler | None = None
    why = ""
    if target != "stderr" and (target == "journal" or os.path.exists(journal_socket)):
        try:
            from systemd.journal import JournalHandler, send
        except ImportError:
            why = "systemd-python is not installed (pip install systemd-python)"
        else:
            handler = JournalHandler(sender_function=sender or send, SYSLOG_IDENTIFIER=identifier)
            handler.setFormatter(logging.Formatter("%(message)s"))
    if handler is None:
        handler = logging.StreamHandler(stream or sys.stderr)
        handler.setFormatter(ReadableFormatter())
    handler._easyvis = _Ours  # type: ignore[attr-defined]
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, "_easyvis", None) is _Ours]:
        root.removeHandler(old)
        old.close()
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
    kind = "stderr" if isinstance(handler, logging.StreamHandler) else "journal"
    if why:
        logging.getLogger(__name__).warning("logging to stderr: %s", why)
    return kind


class Throttled:
    """Logs a repeated problem at most once per ``interval_s`` per key, with how many were held back.

    ``throttle.warning(log, "control", "refused: %s", reason)`` logs the first at once; those
    within the next ``interval_s`` are only counted, and the next line that gets through says
    ``(and 41 more like it since the last such line)``. A flood cannot fill the journal, and the count
    is not lost. Thread-safe; at most ``max_keys`` keys are remembered (the oldest goes first).
    """

    def __init__(self, interval_s: float = 10.0, max_keys: int = 64,
                 clock: Callable[[], float] | None = None) -> None:
        self.interval_s = interval_s
        self.max_keys = max_keys
        self._clock = clock or time.monotonic
        self._lock = threading.Lock()
        self._state: dict[str, list[float]] = {}       # key -> [last logged at, held back since]

    def allow(self, key: str) -> int | None:
        """None: hold this one back (counted); else the number held back since the last line."""
        now = self._clock()
        with self._lock:
            st = self._state.get(key)
            if st is None:
                if len(self._state) >= self.max_keys:
                    self._state.pop(next(iter(self._state)))
                self._state[key] = [now, 0]
                return 0
            if now - st[0] < self.interval_s:
                st[1] += 1
                return None
            held, st[0], st[1] = int(st[1]), now, 0
            return held

    def log(self, logger: logging.Logger, level: int, key: str, msg: str, *args, **kwargs) -> bool:
        """Log ``msg % args`` unless held back; returns whether a line was written."""
        held = self.allow(key)
        if held is None:
            return False
        if held:
            msg = f"{msg} (and {held} more like it since the last such line)"
        logger.log(level, msg, *args, **kwargs)
        return True

    def warning(self, logger: logging.Logger, key: str, msg: str, *args, **kwargs) -> bool:
        return self.log(logger, logging.WARNING, key, msg, *args, **kwargs)
