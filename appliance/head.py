"""The grasper head model: wrist and both jaw tips again, from a native-resolution crop
turned so that the shaft points down.

The pose model sees a whole 640x480 view at 288x224 and a tool head some 60 px across;
its wrist is 5-7 px off and its jaw tips collapse towards each other (their spread does
not follow the opening, models/README.md). This second, small model sees only a 96x96
crop at native resolution, centred ahead of the detected wrist and rotated by the image's
shaft direction (shaft point -> wrist), so every head it sees has the same orientation:
it regresses heatmaps for the wrist, jaw A (left in the crop, as ``dataset.order_jaws``
names it) and jaw B, read out by soft-argmax. One batched call per frame set.

Shapes: ``wrist`` and ``axis`` (2,) image px / unit vector; an affine ``M`` (2, 3) maps
image px to crop px; keypoints (3, 2) wrist, jaw A, jaw B.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from .errors import ModelError
from .onnx_model import make_session

CROP = 96          # crop side, px at native resolution
AHEAD_PX = 24.0    # the crop centre lies this far from the wrist towards the jaws
WRIST, JAW_A, JAW_B = range(3)


def crop_transform(wrist: np.ndarray, axis: np.ndarray, scale: float = 1.0,
                   size: int = CROP, ahead: float = AHEAD_PX) -> np.ndarray:
    """(2, 3) affine image px -> crop px: the shaft axis points down (+y) in the crop and the
    wrist sits ``ahead`` px above the centre. A proper rotation (no mirror), so jaw A, left of
    the image's shaft axis, stays left in the crop."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    R = scale * np.array([[a[1], -a[0]], [a[0], a[1]]])
    c = np.asarray(wrist, float) + ahead * a
    return np.hstack([R, (size / 2 - R @ c)[:, None]])


def to_image(M: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Crop px (..., 2) -> image px through the inverse of M (2, 3)."""
    A, t = M[:, :2], M[:, 2]
    return (np.asarray(q, float) - t) @ np.linalg.inv(A).T


def to_crop(M: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Image px (..., 2) -> crop px."""
    return np.asarray(p, float) @ M[:, :2].T + M[:, 2]


def cut(image: np.ndarray, M: np.ndarray, size: int = CROP) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> (size, size, 3) uint8 crop (border replicated)."""
    return cv2.warpAffine(image, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def head_axis(kp: np.ndarray, conf: np.ndarray, threshold: float) -> np.ndarray | None:
    """The image's shaft direction (2,) at a detection (keypoints (4, 2) jaw A, jaw B, wrist,
    shaft point): shaft point -> wrist, else wrist -> jaws' midpoint; None if neither is known."""
    if conf[2] < threshold:
        return None
    if conf[3] >= threshold:
        d = kp[2] - kp[3]
    elif (conf[:2] >= threshold).all():
        d = (kp[0] + kp[1]) / 2 - kp[2]
    else:
        return None
    n = float(np.hypot(*d))
    return d / n if n > 1.0 else None


class HeadModel:
    """The ONNX head model: ``refine(images, detections)`` moves each grasper's wrist and jaw
    tips in place. Input (N, 3, 96, 96) RGB in [0, 1]; output (N, 3, 2) crop px."""

    def __init__(self, path: str | Path, providers: list[str] | None = None, threads: int = 0):
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: no such head model file; run `appliance train-head` "
                             "or set detector.head_model to \"\" to go without it")
        # the pose model's session options: idle pool threads that spin would take its cores
        # (+5 ms a 5-view frame set here, for 2.5 ms of head model)
        self.session = make_session(self.path, providers or ["CPUExecutionProvider"], threads or 2, spin=False)
        inp, out = self.session.get_inputs()[0], self.session.get_outputs()[0]

        def fits(shape, want):      # a symbolic dimension (a string) fits any size
            return len(shape) == len(want) + 1 and all(not isinstance(a, int) or a == b for a, b in zip(shape[1:], want))

        if not fits(inp.shape, (3, CROP, CROP)) or not fits(out.shape, (3, 2)):
            raise ModelError(f"{self.path}: a head model takes (N, 3, {CROP}, {CROP}) and gives (N, 3, 2); "
                             f"this one takes {inp.shape} and gives {out.shape}")
        self.input_name = inp.name
        self._batch = np.empty((0, 3, CROP, CROP), np.float32)

    def predict(self, crops: np.ndarray) -> np.ndarray:
        """(N, 96, 96, 3) uint8 BGR -> (N, 3, 2) crop px."""
        n = len(crops)
        if self._batch.shape[0] < n:
            self._batch = np.empty((n, 3, CROP, CROP), np.float32)
        np.multiply(crops[..., ::-1].transpose(0, 3, 1, 2), np.float32(1 / 255.0), out=self._batch[:n], casting="unsafe")
        return self.session.run(None, {self.input_name: self._batch[:n]})[0]

    def refine(self, images, detections, threshold: float = 0.3) -> int:
        """Replace, in ``detections`` (per view, lists of dataclasses with .keypoints (4, 2)
        and .kpt_conf (4,), in image px), every grasper (class 0) by one with the head model's
        wrist and jaw tips. Returns how many were refined."""
        jobs, crops = [], []
        for v, dets in enumerate(detections):
            im = images[v] if v < len(images) else None
            if im is None or not dets:
                continue
            for i, d in enumerate(dets):
                if d.cls != 0:
                    continue
                kp, conf = np.asarray(d.keypoints, float), np.asarray(d.kpt_conf, float)
                a = head_axis(kp, conf, threshold)
                if a is None:
                    continue
                M = crop_transform(kp[2], a)
                jobs.append((v, i, d, M))
                crops.append(cut(im, M))
        if not jobs:
            return 0
        q = self.predict(np.stack(crops))
        for (v, i, d, M), qi in zip(jobs, q):
            p = to_image(M, qi)
            kp = np.array(d.keypoints, float)
            kp[[0, 1, 2]] = p[[JAW_A, JAW_B, WRIST]]
            kp.setflags(write=False)
            detections[v][i] = dataclasses.replace(d, keypoints=kp)
        return len(jobs)
