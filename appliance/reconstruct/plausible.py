"""The box's working volume: where a tool or a bean can be. A false match across two views
triangulates wherever the two rays pass nearest, metres from the box on a real recording
(a ChArUco board taken for beans: [7171.8, 11193.6, -1074.0] mm); such a point is not published.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WorkingVolume:
    """An axis-aligned box in the rig frame: ``low_mm`` (3,) and ``high_mm`` (3,)."""

    low_mm: np.ndarray
    high_mm: np.ndarray

    @classmethod
    def around(cls, points_mm: np.ndarray, margin_mm: float) -> WorkingVolume:
        """The box around ``points_mm`` (N, 3) (NaN rows left out), widened by ``margin_mm``."""
        pts = np.asarray(points_mm, float).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        return cls(pts.min(axis=0) - margin_mm, pts.max(axis=0) + margin_mm)

    @classmethod
    def corners(cls, a, b) -> WorkingVolume:
        """The box with opposite corners ``a`` and ``b`` (3,) mm, in any order."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        return cls(np.minimum(a, b), np.maximum(a, b))

    def holds(self, points_mm: np.ndarray) -> bool:
        """True when every seen point of ``points_mm`` ((3,) or (K, 3); NaN rows: not seen) is
        inside (the faces count as inside)."""
        pts = np.asarray(points_mm, float).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        return bool(((pts >= self.low_mm) & (pts <= self.high_mm)).all())


def working_volume(rig, reconstruct_cfg) -> WorkingVolume:
    """``reconstruct.working_volume_mm`` when set, else the box around the cameras' centres, the
    trocar ports and the rig frame's origin (the board on the box floor), widened by
    ``reconstruct.working_margin_mm``."""
    r = reconstruct_cfg
    if r.working_volume_mm:
        return WorkingVolume.corners(*r.working_volume_mm)
    pts = [np.zeros((1, 3)), np.asarray(rig.centers, float).reshape(-1, 3),
           np.asarray(r.ports, float).reshape(-1, 3)]
    return WorkingVolume.around(np.concatenate(pts), r.working_margin_mm)
