"""A real camera's lens on a rendered view: GL draws pinholes, the back-projection overlay must
land on the camera's own (distorted) pixels.

The scene is drawn by a pinhole with the camera's K and pose on a canvas large enough to hold
every ray the lens sees (barrel distortion brings rays from outside the pinhole's frame into the
image's corners); each pixel of the camera's image then takes the canvas pixel its ray hits:
the ideal pixel of OpenCV's model (k1 k2 p1 p2 k3) for that distorted pixel. The maps are made
once per camera (``cv2.undistortPoints`` over the pixel grid, about 50 ms at 640x480).
"""
from __future__ import annotations

import cv2
import numpy as np

from appliance.geometry.rig import Camera

MAX_CANVAS = 2.0   # the canvas at most this many times the image on a side (a fisheye's rim is cut)


class LensWarp:
    """``canvas``: the pinhole camera to render with; ``apply(image, ids)``: the camera's view."""

    def __init__(self, cam: Camera):
        w, h = cam.size
        self.camera = cam
        if not cam.dist.any():
            self.canvas, self._maps = cam, None
            return
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        ideal = cam.undistort(np.stack([u.ravel(), v.ravel()], axis=1)).reshape(h, w, 2)
        x0 = max(np.floor(np.nanmin(ideal[..., 0])), -(MAX_CANVAS - 1) / 2 * w)
        y0 = max(np.floor(np.nanmin(ideal[..., 1])), -(MAX_CANVAS - 1) / 2 * h)
        x1 = min(np.ceil(np.nanmax(ideal[..., 0])), w - 1 + (MAX_CANVAS - 1) / 2 * w)
        y1 = min(np.ceil(np.nanmax(ideal[..., 1])), h - 1 + (MAX_CANVAS - 1) / 2 * h)
        x0, y0 = min(x0, 0.0), min(y0, 0.0)
        x1, y1 = max(x1, w - 1.0), max(y1, h - 1.0)
        K = cam.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        size = (int(x1 - x0) + 1, int(y1 - y0) + 1)
        self.canvas = Camera(cam.name, size, K, np.zeros(5), cam.R, cam.t)
        self._maps = ((ideal[..., 0] - x0).astype(np.float32), (ideal[..., 1] - y0).astype(np.float32))

    def apply(self, image: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The canvas's (H', W', 3) image and (H', W') ids as the camera's lens sees them, (H, W)."""
        if self._maps is None:
            return image, ids
        mx, my = self._maps
        img = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return img, cv2.remap(ids, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
