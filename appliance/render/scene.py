"""The state of the simulated box at one instant, and its exact ground truth.

A grasper is inserted through a fixed port in the box lid: its pose is the wrist
position, the roll about the shaft and the jaw opening; the shaft direction
follows from the port (the instrument pivots there, as in a real trainer).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from appliance.render import meshes



@dataclass(frozen=True)
class Grasper:
    """wrist_mm (3,), port_mm (3,) the pivot in the lid, roll_deg, jaw opening_deg."""

    wrist_mm: tuple[float, float, float]
    port_mm: tuple[float, float, float]
    roll_deg: float = 0.0
    opening_deg: float = 30.0

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit vector from the wrist towards the handle (along the shaft)."""
        d = np.asarray(self.port_mm, float) - np.asarray(self.wrist_mm, float)
        return d / np.linalg.norm(d)

    def transform(self) -> np.ndarray:
        """4x4 tool-to-world transform (tool +z = axis, origin at the wrist)."""
        z = self.axis
        ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(ref, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        c, s = np.cos(np.radians(self.roll_deg)), np.sin(np.radians(self.roll_deg))
        x, y = c * x + s * y, -s * x + c * y
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = self.wrist_mm
        return T

    def keypoints(self) -> np.ndarray:
        """(4, 3) world keypoints: jaw tip A, jaw tip B, wrist, shaft point (mm)."""
        T = self.transform()
        k = meshes.grasper_keypoints_tool(self.opening_deg)
        return k @ T[:3, :3].T + T[:3, 3]

    def jaw_center(self) -> np.ndarray:
        """Where a grasped bean sits: between the jaws, 10 mm ahead of the wrist."""
        return np.asarray(self.wrist_mm, float) - 10.0 * self.axis


@dataclass(frozen=True)
class Bean:
    center_mm: tuple[float, float, float]
    yaw_deg: float = 0.0
    color: tuple[float, float, float] = (0.55, 0.32, 0.16)

    def transform(self) -> np.ndarray:
        c, s = np.cos(np.radians(self.yaw_deg)), np.sin(np.radians(self.yaw_deg))
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.center_mm
        return T


@dataclass(frozen=True)
class Scene:
    """Everything that moves, at one instant. Static parts (box, cups) are in the layout."""

    graspers: tuple[Grasper, ...]
    beans: tuple[Bean, ...]
    time_s: float = 0.0
    cups_mm: tuple[tuple[float, float], ...] = ((55.0, 30.0), (-55.0, 35.0))
    marker: bool = False

    def grasper_keypoints(self) -> np.ndarray:
        """(T, 4, 3) world keypoints of every grasper."""
        if not self.graspers:
            return np.zeros((0, 4, 3))
        return np.stack([g.keypoints() for g in self.graspers])

    def bean_centers(self) -> np.ndarray:
        """(B, 3) world bean centres."""
        if not self.beans:
            return np.zeros((0, 3))
        return np.array([b.center_mm for b in self.beans], dtype=float)


@dataclass(frozen=True)
class Look:
    """Appearance randomised per dataset image (the simulator's domain randomisation)."""

    floor_texture: int = 0
    light_dir: tuple[float, float, float] = (0.2, -0.4, 1.0)
    light_intensity: float = 1.0
    ambient: float = 0.30
    tool_color: tuple[float, float, float] = (0.16, 0.16, 0.17)
    jaw_color: tuple[float, float, float] = (0.62, 0.63, 0.66)
    marker_color: tuple[float, float, float] = (0.10, 0.85, 0.20)
    wall_color: tuple[float, float, float] = (0.20, 0.20, 0.22)
    cup_color: tuple[float, float, float] = (0.85, 0.85, 0.80)
    extra: dict = field(default_factory=dict)
