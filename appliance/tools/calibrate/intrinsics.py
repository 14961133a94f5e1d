"""Per-camera intrinsics from board views (cv2.calibrateCamera), outlier views dropped."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from appliance.errors import CalibrationError
from appliance.tools.calibrate.observations import coverage

MIN_VIEWS = 4


@dataclass(frozen=True)
class Intrinsics:
    """K (3, 3), dist (5,) OpenCV k1 k2 p1 p2 k3; rms_px over the views kept; used: (F,) bool."""

    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    used: np.ndarray

    @property
    def views_used(self) -> int:
        return int(self.used.sum())


def usable_views(uv: np.ndarray, object_points: np.ndarray, min_corners: int = 6) -> np.ndarray:
    """(F,) bool: views with enough corners that do not all lie on one line.

    uv: (F, M, 2) NaN = unseen; object_points: (M, 3). A line of corners gives no
    homography, and OpenCV fails on such a view instead of skipping it.
    """
    seen = np.isfinite(uv[..., 0])
    ok = seen.sum(1) >= min_corners
    for f in np.flatnonzero(ok):
        p = object_points[seen[f], :2]
        s = np.linalg.svd(p - p.mean(0), compute_uv=False)
        ok[f] = s[1] > 0.05 * s[0]
    return ok


def pick_spread(candidates: np.ndarray, n: int) -> np.ndarray:
    """n of the candidate frame indices, evenly spread over the recording (board poses
    change slowly, so neighbours add little but time)."""
    if len(candidates) <= n:
        return candidates
    return candidates[np.round(np.linspace(0, len(candidates) - 1, n)).astype(int)]


def calibrate_intrinsics(uv: np.ndarray, object_points: np.ndarray, size: tuple[int, int],
                         name: str = "camera", min_corners: int = 6, max_views: int = 100,
                         outlier_factor: float = 3.0, min_outlier_px: float = 1.0,
                         flags: int | None = None) -> Intrinsics:
    """Intrinsics of one camera.

    uv: (F, M, 2) distorted pixels of the M board corners per view, NaN = unseen;
    object_points: (M, 3) board frame, mm; size: (width, height) px.
    Views whose RMS error exceeds max(outlier_factor x median, min_outlier_px)
    are dropped and the camera calibrated again (blur, a misdetected corner).
    flags: cv2.CALIB_* (default: square pixels; k3 only with 12+ views covering
    half the image or more).
    """
    F = uv.shape[0]
    cand = np.flatnonzero(usable_views(uv, object_points, min_corners))
    if len(cand) < MIN_VIEWS:
        raise CalibrationError(
            f"camera {name}: only {len(cand)} usable board views for intrinsics (need at least "
            f"{MIN_VIEWS}, better 15 or more, tilted and covering the whole image); record more "
            f"views or pass --intrinsics with a known calibration")
    views = pick_spread(cand, max_views)
    # Few views cannot pin k3 down; it then only soaks up noise at the image edge.
    if flags is None:
        # Square pixels (true of the USB cameras we use) remove a focal/aspect trade-off that
        # board views in the image centre cannot settle; on the caliscope recording
        # (corners on 15-29% of the image) fixing it halved the worst camera-centre error.
        # k3 acts only near the image edge: without corners there it just absorbs noise.
        flags = cv2.CALIB_FIX_ASPECT_RATIO
        if len(views) < 12 or (coverage(uv[views], size) > 0).mean() < 0.5:
            flags |= cv2.CALIB_FIX_K3
    for _ in range(3):
        obj = [object_points[np.isfinite(uv[f, :, 0])].astype(np.float32) for f in views]
        img = [uv[f][np.isfinite(uv[f, :, 0])].astype(np.float32) for f in views]
        try:
            rms, K, dist, _, _, _, _, per_view = cv2.calibrateCameraExtended(
                obj, img, tuple(size), np.eye(3), None, flags=flags)   # eye: fx/fy = 1
        except cv2.error as exc:
            raise CalibrationError(f"camera {name}: OpenCV calibration failed on {len(views)} "
                                   f"views ({exc.err}); record more varied board views") from None
        per_view = np.asarray(per_view).ravel()
        keep = per_view <= max(outlier_factor * np.median(per_view), min_outlier_px)
        if keep.all() or keep.sum() < MIN_VIEWS:
            break
        views = views[keep]
    used = np.zeros(F, bool)
    used[views] = True
    return Intrinsics(np.asarray(K, float), np.asarray(dist, float).ravel()[:5], float(rms), used)
