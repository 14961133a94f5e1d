"""The box without the tools, per view: a few synced frame sets, the tools masked out, a median.

A grasper's detection box holds its head (jaws and wrist); its shaft runs on from the wrist
through the shaft keypoint to the edge of the image, so the mask is the box and that band,
both grown by a margin. Per view and pixel the median of the frames in which no tool covers
it; a pixel covered in every frame is unknown (False in the mask).

Shapes: images (H, W, 3) uint8 BGR; masks (H, W) bool, True where the box is seen.
"""
from __future__ import annotations

import time
from typing import Callable

import cv2
import numpy as np

from appliance.skeleton import GRASPER, SHAFT, WRIST


def tool_mask(detections: list, shape: tuple[int, int], margin_px: int) -> np.ndarray:
    """(H, W) bool, True where a detected grasper (``detections`` of one view: ``cls``, ``box``
    (4,) x0 y0 x1 y1 px, ``keypoints`` (K, 2) px) or its shaft may be."""
    h, w = shape
    m = np.zeros((h, w), np.uint8)
    for d in detections:
        if d.cls != GRASPER:
            continue
        x0, y0, x1, y1 = (float(v) for v in d.box)
        cv2.rectangle(m, (int(x0 - margin_px), int(y0 - margin_px)),
                      (int(np.ceil(x1 + margin_px)), int(np.ceil(y1 + margin_px))), 1, thickness=-1)
        k = np.asarray(d.keypoints, float)
        wrist, shaft = k[WRIST], k[SHAFT]
        axis = shaft - wrist
        if np.isfinite(axis).all() and np.linalg.norm(axis) > 1.0:
            far = wrist + axis / np.linalg.norm(axis) * 2 * (h + w)    # past the image's edge
            thick = int(0.5 * min(x1 - x0, y1 - y0)) + 2 * margin_px
            cv2.line(m, tuple(int(v) for v in wrist), tuple(int(v) for v in far), 1, thickness=max(1, thick))
    return m.astype(bool)


def clean_views(images: list[list[np.ndarray | None]],
                masks: list[list[np.ndarray]]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per view the median image over the frame sets where the box is seen. ``images`` and
    ``masks``: N frame sets x V views (an image None: that view was missing). Returns V images
    and V masks (True where at least one frame saw the box)."""
    V = len(images[0])
    out_img, out_mask = [], []
    for v in range(V):
        frames = [(fs[v], ms[v]) for fs, ms in zip(images, masks) if fs[v] is not None]
        if not frames:
            raise ValueError(f"view {v} is missing from every frame set")
        stack = np.stack([f.astype(np.float32) for f, _ in frames])          # (N, H, W, 3)
        seen = np.stack([m for _, m in frames])                               # (N, H, W)
        stack[~seen] = np.nan
        stack.sort(axis=0)                                                    # NaN last
        n = seen.sum(axis=0)
        mid = np.maximum(n - 1, 0) // 2
        lo = np.take_along_axis(stack, mid[None, ..., None].repeat(3, -1), 0)[0]
        hi = np.take_along_axis(stack, (mid + (n + 1) % 2 * (n > 0))[None, ..., None].repeat(3, -1), 0)[0]
        img = np.nan_to_num((lo + hi) / 2)
        out_img.append(np.clip(img + 0.5, 0, 255).astype(np.uint8))
        out_mask.append(n > 0)
    return out_img, out_mask


def take_framesets(source, detect, frames: int, spacing_s: float, margin_px: int,
                   timeout_s: float = 30.0, progress: Callable[[str], None] | None = None,
                   cameras: list[str] | None = None):
    """``frames`` frame sets from an open ``source`` (drivers' CameraSource), at least ``spacing_s``
    apart by their capture times, each view's tools masked with ``detect`` (a DetectStage; None:
    the tools are out of the box). Returns (N x V images, N x V masks), the views in the order
    of ``cameras`` (the rig's names; default the source's order)."""
    images, masks = [], []
    last_ns = None
    end = time.monotonic() + timeout_s
    while len(images) < frames:
        if time.monotonic() > end:
            raise TimeoutError(f"only {len(images)} of {frames} frame sets in {timeout_s:.0f} s")
        fs = source.read(timeout_s=1.0)
        if fs is None:
            if getattr(source, "finished", False):
                break
            continue
        if last_ns is not None and fs.capture_ns - last_ns < spacing_s * 1e9:
            continue
        last_ns = fs.capture_ns
        ims = fs.images()
        dets = detect.detect_frameset(fs) if detect is not None else [[] for _ in ims]
        ms = [None if im is None else ~tool_mask(d, im.shape[:2], margin_px) for im, d in zip(ims, dets)]
        if cameras is not None:
            missing = [c for c in cameras if c not in fs.cameras]
            if missing:
                raise ValueError(f"the source has no camera {missing} of the calibration's {list(cameras)} "
                                 f"(it has {list(fs.cameras)})")
            order = [fs.cameras.index(c) for c in cameras]
            ims, ms = [ims[i] for i in order], [ms[i] for i in order]
        images.append(ims)
        masks.append(ms)
        if progress:
            tools = sum(1 for d in dets for x in d if x.cls == GRASPER)
            progress(f"background: frame set {len(images)}/{frames} (seq {fs.sequence}, "
                     f"{tools} graspers masked)")
    masks = [[m if m is not None else np.zeros(1, bool) for m in ms] for ms in masks]
    return images, masks
