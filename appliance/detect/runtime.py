"""ONNX Runtime, imported the one way the appliance uses it: telemetry off, its logger quiet.

ONNX Runtime's Linux wheels (1.32 here) carry Microsoft's 1DS telemetry: at import it makes a
device id and keeps it in ``$HOME/.cache/Microsoft/DeveloperTools/.onnxruntime``. The service
user has no home, so `appliance doctor` as that user printed "Failed to persist telemetry device
ID; using an in-memory identifier" into its table. An operating-room appliance sends and prints
no telemetry: ``ORT_DISABLE_TELEMETRY=1`` before the import turns all of it off (checked with
1.32 as a user without a home: no line, no file), ``disable_telemetry_events()`` after it for a
build that knows only that. Its default logger (the process-wide one, before any session's
own) shows errors only unless ``EASYVIS_ORT_LOG`` asks for more: verbose, info, warning, error
or fatal.
"""
from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

LOG_ENV = "EASYVIS_ORT_LOG"
SEVERITY = {"verbose": 0, "info": 1, "warning": 2, "error": 3, "fatal": 4}
QUIET = "error"


def log_severity() -> int:
    """ONNX Runtime's log severity level: ``$EASYVIS_ORT_LOG`` (a name of SEVERITY), else error."""
    name = os.environ.get(LOG_ENV, "").strip().lower() or QUIET
    if name not in SEVERITY:
        log.warning("%s=%r: not one of %s; ONNX Runtime logs errors only", LOG_ENV, name,
                    ", ".join(SEVERITY))
        name = QUIET
    return SEVERITY[name]


def onnxruntime():
    """The ``onnxruntime`` module, telemetry off and its default logger at ``log_severity()``."""
    os.environ["ORT_DISABLE_TELEMETRY"] = "1"      # read when the module first loads
    import onnxruntime as ort

    try:
        ort.disable_telemetry_events()
        ort.set_default_logger_severity(log_severity())
    except AttributeError:          # an older build without them: nothing to turn off
        pass
    return ort
