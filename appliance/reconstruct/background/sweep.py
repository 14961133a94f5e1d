"""Depth of every pixel of one view from the others: a plane sweep, then a per-pixel refinement.

The views are compared by zero-mean normalised cross-correlation (ZNCC) over a square
window, which a view's own light (the simulator's head light, a real camera's exposure)
does not change. Per reference view:

1. sweep: at half resolution, fronto-parallel planes evenly spaced in inverse depth; each
   other view is warped onto the reference by the plane's homography, and the plane that
   the views agree on best wins (a parabola through the neighbours places it between planes);
2. refine: at full resolution each pixel's own inverse depth is moved by +-step, every other
   view resampled there (``cv2.remap``), a parabola through the three scores, the step halved.
   A window then follows the surface as estimated, not a fronto-parallel plane: the floor
   seen at a slant matches as well as a wall seen square.

A view's score is the mean of its best half of the other views (at least two), so a view in
which the point is hidden or masked out (a tool) does not pull it down.

Shapes: images (H, W) float32 grey in [0, 1]; masks (H, W) bool, True where the box is seen.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from appliance.config.background import Background
from appliance.geometry.rig import Camera

_EPS = 1e-6


@dataclass(frozen=True)
class DepthMap:
    """One view's depth: depth (H, W) float32 mm along the camera's z, NaN where unknown;
    score (H, W) float32 the ZNCC the depth was chosen with."""

    depth: np.ndarray
    score: np.ndarray


def _box(a: np.ndarray, win: int) -> np.ndarray:
    return cv2.boxFilter(a, cv2.CV_32F, (win, win), borderType=cv2.BORDER_REFLECT)


class _Window:
    """A reference image's window statistics, for ZNCC against any resampled view."""

    def __init__(self, image: np.ndarray, win: int):
        self.image, self.win = image, win
        self.mean = _box(image, win)
        self.var = np.maximum(_box(image * image, win) - self.mean * self.mean, 0.0)

    def zncc(self, other: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """(H, W) ZNCC with ``other`` (the same pixels in another view); -1 where less than 90%
        of the window is ``valid`` (inside that view and not masked there)."""
        w = self.win
        m = _box(other, w)
        var = _box(other * other, w) - m * m
        cov = _box(self.image * other, w) - self.mean * m
        ncc = cov / np.sqrt(np.maximum(self.var * var, _EPS * _EPS))
        ncc[(_box(valid, w) < 0.9) | (var < _EPS)] = -1.0
        return ncc


def _aggregate(scores: list[np.ndarray]) -> np.ndarray:
    """(H, W): per pixel the mean of the best half (at least two) of the views' scores."""
    s = np.stack(scores)
    k = min(len(scores), max(2, len(scores) // 2))
    if k < len(scores):
        s = -np.partition(-s, k - 1, axis=0)[:k]
    return s.mean(axis=0)


def _scaled(cam: Camera, scale: float) -> np.ndarray:
    """K of ``cam`` for an image scaled by ``scale`` (pixel centres kept)."""
    K = cam.K.copy()
    K[:2] *= scale
    K[0, 2] = (cam.K[0, 2] + 0.5) * scale - 0.5
    K[1, 2] = (cam.K[1, 2] + 0.5) * scale - 0.5
    return K


def _relative(ref: Camera, src: Camera) -> tuple[np.ndarray, np.ndarray]:
    """R, t taking the reference camera's frame to the source camera's."""
    R = src.R @ ref.R.T
    return R, src.t - R @ ref.t


def _parabola(lo: np.ndarray, mid: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Offset in [-1, 1] of the peak of the parabola through scores at -1, 0, +1 (0 where flat)."""
    den = lo - 2 * mid + hi
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(den < -_EPS, 0.5 * (lo - hi) / den, 0.0)
    return np.clip(off, -1.0, 1.0)


def sweep(ref: Camera, image: np.ndarray, others: list[tuple[Camera, np.ndarray, np.ndarray]],
          p: Background) -> tuple[np.ndarray, np.ndarray, float]:
    """Coarse inverse depth (h, w) at half resolution, its score, and the plane step (1/mm)."""
    K_r = _scaled(ref, 0.5)
    h, w = image.shape[0] // 2, image.shape[1] // 2
    small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    win = max(3, p.window_px // 2 | 1)
    stats = _Window(small, win)
    srcs = []
    for cam, img, mask in others:
        R, t = _relative(ref, cam)
        srcs.append((_scaled(cam, 0.5), R, t, cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA),
                     cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)))
    inv = np.linspace(1.0 / p.depth_min_mm, 1.0 / p.depth_max_mm, p.planes)
    K_r_inv = np.linalg.inv(K_r)
    n = np.array([0.0, 0.0, 1.0])
    scores = np.empty((p.planes, h, w), np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for i, rho in enumerate(inv):
        per_view = []
        for K_s, R, t, img_s, mask_s in srcs:
            H = K_s @ (R + rho * np.outer(t, n)) @ K_r_inv    # the plane z = 1 / rho, ref -> source
            warped = cv2.warpPerspective(img_s, H, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
            valid = cv2.warpPerspective(mask_s, H, (w, h), flags=flags, borderValue=0.0)
            per_view.append(stats.zncc(warped, (valid > 0.99).astype(np.float32)))
        scores[i] = _aggregate(per_view)
    best = scores.argmax(axis=0)
    rows, cols = np.indices(best.shape)
    mid = scores[best, rows, cols]
    lo = scores[np.maximum(best - 1, 0), rows, cols]
    hi = scores[np.minimum(best + 1, p.planes - 1), rows, cols]
    off = _parabola(lo, mid, hi)
    off[(best == 0) | (best == p.planes - 1)] = 0.0
    step = float(inv[1] - inv[0])
    return (inv[best] + off * step).astype(np.float32), mid, step


class _Resampler:
    """Another view's image at the reference's pixels for a per-pixel inverse depth."""

    def __init__(self, ref: Camera, cam: Camera, image: np.ndarray, mask: np.ndarray, size: tuple[int, int]):
        w, h = size
        R, t = _relative(ref, cam)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(ref.K).T   # (H, W, 3), z = 1
        # source homogeneous pixel of depth d = 1 / rho: K_s (R ray + rho t) (times d)
        self.a = (rays @ (cam.K @ R).T).astype(np.float32)
        self.b = (cam.K @ t).astype(np.float32)
        self.image, self.mask = image, mask.astype(np.float32)

    def __call__(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = self.a[..., 0] + rho * self.b[0]
        y = self.a[..., 1] + rho * self.b[1]
        z = self.a[..., 2] + rho * self.b[2]
        with np.errstate(invalid="ignore", divide="ignore"):
            mx, my = x / z, y / z
        bad = ~(z > _EPS)
        mx[bad], my[bad] = -1e4, -1e4
        img = cv2.remap(self.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        valid = cv2.remap(self.mask, mx, my, cv2.INTER_LINEAR, borderValue=0.0)
        return img, (valid > 0.99).astype(np.float32)


def _smooth(rho: np.ndarray, score: np.ndarray, win: int) -> np.ndarray:
    """The inverse depth smoothed over about a window (a Gaussian of sigma a third of it), each
    pixel weighted by how well it matched: a cup's rim that matched nowhere does not drag the
    floor beside it along."""
    w = np.clip(score, 0.0, 1.0).astype(np.float32) ** 4 + 1e-4
    sigma = win / 3.0
    num = cv2.GaussianBlur((w * rho).astype(np.float32), (0, 0), sigma)
    return num / cv2.GaussianBlur(w, (0, 0), sigma)


def depth_map(ref: Camera, image: np.ndarray, mask: np.ndarray,
              others: list[tuple[Camera, np.ndarray, np.ndarray]], p: Background) -> DepthMap:
    """The depth of view ``ref`` (its grey ``image`` and ``mask``) from ``others``: (camera, grey
    image, mask) of each other view. Cameras are pinholes here (undistort first)."""
    if not others:
        raise ValueError("a depth map needs at least one other view")
    h, w = image.shape
    rho_small, _, step = sweep(ref, image, others, p)
    rho = cv2.resize(rho_small, (w, h), interpolation=cv2.INTER_LINEAR)
    stats = _Window(image, p.window_px | 1)
    views = [_Resampler(ref, cam, img, m, (w, h)) for cam, img, m in others]

    def score(r: np.ndarray) -> np.ndarray:
        return _aggregate([stats.zncc(*view(r)) for view in views])

    delta = abs(step) / 2
    mid = score(rho)
    for _ in range(p.refine_iterations):
        # the window follows a smooth surface: scored pixel by pixel, the depths of a window's
        # pixels would wander apart and the window match worse each step
        rho = _smooth(rho, mid, p.window_px)
        lo, mid, hi = score(rho - delta), score(rho), score(rho + delta)
        off = _parabola(lo, mid, hi)
        # where an end beats the middle, step there whole; else to the parabola's peak
        off = np.where((lo > mid) & (lo >= hi), -1.0, np.where((hi > mid) & (hi > lo), 1.0, off))
        rho = rho + off * delta
        delta /= 2
    mid = score(rho)
    ok = (mid >= p.min_score) & (np.sqrt(stats.var) >= p.min_texture) & mask & (rho > 0)
    with np.errstate(divide="ignore"):
        depth = np.where(ok, 1.0 / rho, np.nan).astype(np.float32)
    return DepthMap(depth, mid.astype(np.float32))
