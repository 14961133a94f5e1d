"""Trocar camera arrays of the simulated box: five micro-cameras around a trocar tip.

Each array's cameras sit on a ring around the trocar axis and converge on the
task area, like the EasyVis arrays. Two arrays (left, right) make the 10-view rig.
"""
from __future__ import annotations

import numpy as np

from appliance.geometry.rig import Camera, Rig
from appliance.geometry.viewpoint import intrinsics, look_at

# trocar tip and the point its axis aims at (mm, box frame)
ARRAYS = {
    "left": ((-40.0, -60.0, 88.0), (-5.0, 10.0, 0.0)),
    "right": ((40.0, -60.0, 88.0), (5.0, 10.0, 0.0)),
}
RING_RADIUS_MM = 26.0
CAMERAS_PER_ARRAY = 5


def trocar_array(name: str, width: int = 640, height: int = 480, hfov_deg: float = 80.0) -> list[Camera]:
    tip, aim = (np.asarray(v) for v in ARRAYS[name])
    axis = (aim - tip) / np.linalg.norm(aim - tip)
    e1 = np.cross(axis, (0, 0, 1.0))
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    K = intrinsics(width, height, hfov_deg)
    cams = []
    for i in range(CAMERAS_PER_ARRAY):
        a = 2 * np.pi * i / CAMERAS_PER_ARRAY + np.pi / 2
        eye = tip + RING_RADIUS_MM * (np.cos(a) * e1 + np.sin(a) * e2)
        # each camera converges on the aim point, slightly spread so views differ
        target = aim + 25.0 * (np.cos(a) * e1 + np.sin(a) * e2) * 0.5
        R, t = look_at(eye, target)
        cams.append(Camera(f"{name}{i}", (width, height), K, np.zeros(5), R, t))
    return cams


def sim_rig(arrays=("left",), width: int = 640, height: int = 480, hfov_deg: float = 80.0) -> Rig:
    cams = []
    for a in arrays:
        cams += trocar_array(a, width, height, hfov_deg)
    return Rig(cams)


def perturb(rig: Rig, rot_deg: float, trans_mm: float, seed: int = 0) -> Rig:
    """The rig with every camera's pose nudged by rot_deg / trans_mm (a realistic calibration error)."""
    import cv2

    rng = np.random.default_rng(seed)
    cams = []
    for c in rig.cameras:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        dR = cv2.Rodrigues(axis * np.radians(rot_deg))[0]
        dt = rng.normal(size=3)
        dt *= trans_mm / np.linalg.norm(dt)
        cams.append(c.with_pose(dR @ c.R, c.t + dt))
    return Rig(cams)
