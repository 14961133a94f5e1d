"""One exception family. Each message says what is wrong, where (file, key,
device, camera) and how to fix it; the CLI prints it without a traceback."""
from __future__ import annotations


class ApplianceError(Exception):
    """Base of every error the appliance reports to a person."""

    exit_code = 2


class ConfigError(ApplianceError):
    """A configuration file is unreadable or invalid."""


class CalibrationError(ApplianceError):
    """A camera rig / calibration is invalid or inconsistent with the input."""


class GeometryError(ApplianceError):
    """Input to a geometry routine has the wrong shape or values."""


class RenderError(ApplianceError):
    """The off-screen GL context or a mesh could not be set up."""


class ModelError(ApplianceError):
    """The detector model is missing, corrupt or incompatible."""


class DeviceError(ApplianceError):
    """A camera or USB device is missing or misbehaving."""


class ControlRefused(ApplianceError):
    """A control message that is valid on the wire but cannot be applied (out of the box, too
    many viewpoints, a camera that cannot be built); the message says which and why."""


class StartError(ApplianceError):
    """``appliance run`` cannot start with this config or calibration. A restart cannot fix that,
    so it exits 78 (EX_CONFIG), which the unit does not restart on (RestartPreventExitStatus=)."""

    exit_code = 78
