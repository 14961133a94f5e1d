"""A virtual viewpoint moved the way a person drags it: orbit about the target, zoom along the ray.

The gateway keeps one :class:`Orbit` per (box, view), starts it from the config's viewpoint of
that name, and sends the result to the daemon as a ControlMessage. The eye stays above the
floor and within reach of the box, whatever the browser asks for.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

MIN_ELEVATION_DEG = 5.0       # never under the floor, never straight down (the up vector is z)
MAX_ELEVATION_DEG = 85.0
MIN_DISTANCE_MM = 60.0        # closer than this the box's walls fill the view
MAX_DISTANCE_MM = 1500.0

# A view the config does not name (another box's, or one added by a control message) starts here.
DEFAULT_EYE_MM = (150.0, -170.0, 110.0)
DEFAULT_TARGET_MM = (0.0, 15.0, 5.0)


@dataclass(frozen=True)
class Orbit:
    """Eye on a sphere about ``target``: azimuth in the floor plane from +x, elevation above it."""

    target: tuple[float, float, float]
    azimuth_deg: float
    elevation_deg: float
    distance_mm: float
    fov_deg: float = 60.0

    @classmethod
    def from_eye(cls, eye, target, fov_deg: float = 60.0) -> Orbit:
        dx, dy, dz = (e - t for e, t in zip(eye, target))
        r = math.sqrt(dx * dx + dy * dy + dz * dz) or MIN_DISTANCE_MM
        o = cls(tuple(float(t) for t in target), math.degrees(math.atan2(dy, dx)),
                math.degrees(math.asin(max(-1.0, min(1.0, dz / r)))), r, float(fov_deg))
        return o.clamped()

    def clamped(self) -> Orbit:
        az = (self.azimuth_deg + 180.0) % 360.0 - 180.0
        return replace(self, azimuth_deg=az,
                       elevation_deg=min(MAX_ELEVATION_DEG, max(MIN_ELEVATION_DEG, self.elevation_deg)),
                       distance_mm=min(MAX_DISTANCE_MM, max(MIN_DISTANCE_MM, self.distance_mm)))

    def orbit(self, d_azimuth_deg: float, d_elevation_deg: float) -> Orbit:
        return replace(self, azimuth_deg=self.azimuth_deg + d_azimuth_deg,
                       elevation_deg=self.elevation_deg + d_elevation_deg).clamped()

    def zoom(self, factor: float) -> Orbit:
        """``factor`` < 1 brings the eye closer."""
        return replace(self, distance_mm=self.distance_mm * factor).clamped()

    @property
    def eye(self) -> tuple[float, float, float]:
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        r = self.distance_mm
        tx, ty, tz = self.target
        return (round(tx + r * math.cos(el) * math.cos(az), 2), round(ty + r * math.cos(el) * math.sin(az), 2),
                round(tz + r * math.sin(el), 2))

    def as_dict(self) -> dict:
        return {"eye": list(self.eye), "target": list(self.target), "fov_deg": self.fov_deg,
                "azimuth_deg": round(self.azimuth_deg, 1), "elevation_deg": round(self.elevation_deg, 1),
                "distance_mm": round(self.distance_mm, 1)}
