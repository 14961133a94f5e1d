"""Back-projection error (paper Sec. IV-C): BPE_PD, BPE_PPw, BPE_PPh.

BPE_PD is the mean, over every reconstructed point in every view that observed
it, of the pixel distance between the detected point and the reconstruction
projected back into that view. PPw / PPh are BPE_PD as a share of the image
width / height (the paper prints them in percent).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.errors import GeometryError
from appliance.geometry.rig import Rig


@dataclass(frozen=True)
class BPE:
    pd_px: float
    ppw: float  # fraction of the image width (x100 for the paper's %)
    pph: float
    count: int  # number of (view, point) distances averaged

    def as_dict(self) -> dict:
        return {"BPE_PD": self.pd_px, "BPE_PPw": self.ppw, "BPE_PPh": self.pph, "n": self.count}


def back_projection_distances(rig: Rig, X: np.ndarray, uv: np.ndarray,
                              used: np.ndarray | None = None) -> np.ndarray:
    """(V, N) distance in pixels from detections uv (V, N, 2) to rig.project(X);
    NaN where a view did not observe the point (or, with ``used``, did not use it)."""
    uv = rig.check_views(uv, "detections")
    X = np.asarray(X, dtype=float)
    if X.shape != (uv.shape[1], 3):
        raise GeometryError(f"3D points: expected shape ({uv.shape[1]}, 3), got {X.shape}")
    d = np.linalg.norm(rig.project(X) - uv, axis=-1)
    if used is not None:
        d = np.where(used, d, np.nan)
    return d


def bpe(rig: Rig, X: np.ndarray, uv: np.ndarray, used: np.ndarray | None = None) -> BPE:
    """BPE over all reconstructed points and all views that saw them."""
    d = back_projection_distances(rig, X, uv, used)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return BPE(float("nan"), float("nan"), float("nan"), 0)
    # All cameras of one rig share an image size in practice; use each view's own.
    sizes = np.array([c.size for c in rig.cameras], dtype=float)
    w, h = sizes[:, 0].mean(), sizes[:, 1].mean()
    pd = float(d.mean())
    return BPE(pd, pd / w, pd / h, int(d.size))
