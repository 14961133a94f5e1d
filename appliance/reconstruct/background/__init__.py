"""The box's background reconstructed from the array's own calibrated views (multi-view stereo).

``reconstruct_background(rig, images, masks, params)``: per view a depth map from its nearest
other views (``sweep.py``: a plane sweep, refined per pixel), the depth maps checked against
one another and fused, one textured mesh of the views' patches (``fuse.py``), in the rig frame
(mm). ``save_background`` writes it as GLB (one file: the mesh and its texture), which
``render.background`` names and the renderer draws with its texture.

This sits in ``reconstruct`` (below ``pipeline``) so the daemon's loop can rebuild its background
itself; taking frame sets from a source and masking the tools out is ``tools/background.py``'s.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import trimesh

from appliance.config.background import Background
from appliance.errors import GeometryError
from appliance.geometry.rig import Camera, Rig
from appliance.reconstruct.background.fuse import fuse, mesh
from appliance.reconstruct.background.sweep import depth_map


@dataclass
class BackgroundCapture:
    """A reconstructed background: ``mesh`` (rig frame, mm, textured); per view its fused depth
    (H, W) float32 mm (NaN where none, undistorted pixels) and seconds per step."""

    mesh: trimesh.Trimesh
    cameras: list[Camera]                    # the pinhole cameras the depths are in
    depths: list[np.ndarray]
    seconds: dict[str, float] = field(default_factory=dict)


def pinhole(cam: Camera) -> Camera:
    """``cam`` without lens distortion (the camera its undistorted image is taken with)."""
    return Camera(cam.name, cam.size, cam.K, np.zeros(5), cam.R, cam.t)


def undistort(cam: Camera, image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``image`` (H, W, 3) and ``mask`` (H, W) bool as the pinhole camera ``pinhole(cam)`` sees them."""
    if not cam.dist.any():
        return image, mask
    mx, my = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, cam.K, tuple(cam.size), cv2.CV_32FC1)
    img = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    m = cv2.remap(mask.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderValue=0) > 0
    return img, m


def _nearest(rig: Rig, v: int, k: int) -> list[int]:
    d = np.linalg.norm(rig.centers - rig.centers[v], axis=1)
    d[v] = np.inf
    return [int(i) for i in np.argsort(d)[:k] if np.isfinite(d[i])]


def reconstruct_background(rig: Rig, images: list[np.ndarray], masks: list[np.ndarray] | None,
                           p: Background = Background(),
                           progress: Callable[[str], None] | None = None) -> BackgroundCapture:
    """The box seen by ``rig``'s V views: ``images`` V (H, W, 3) uint8 BGR, ``masks`` V (H, W)
    bool, True where the box is seen (False: a tool, or nothing known); None: all of it."""
    if len(images) != len(rig) or len(rig) < 2:
        raise GeometryError(f"background: {len(images)} images for a rig of {len(rig)} cameras "
                            f"{rig.names}; it needs one image per camera, at least two cameras")
    masks = masks if masks is not None else [np.ones(im.shape[:2], bool) for im in images]
    for cam, im, m in zip(rig.cameras, images, masks):
        if im.shape[:2] != (cam.size[1], cam.size[0]) or m.shape != im.shape[:2]:
            raise GeometryError(f"background: camera {cam.name!r} is {cam.size[0]}x{cam.size[1]} "
                                f"but its image is {im.shape[1]}x{im.shape[0]} (mask {m.shape[::-1]})")
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    cams = [pinhole(c) for c in rig.cameras]
    und = [undistort(c, im, m) for c, im, m in zip(rig.cameras, images, masks)]
    colour = [u[0] for u in und]
    masks = [u[1] for u in und]
    grey = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0 for im in colour]
    depths = []
    for v, cam in enumerate(cams):
        if progress:
            progress(f"background: depth of view {cam.name} ({v + 1}/{len(cams)})")
        src = [(cams[s], grey[s], masks[s]) for s in _nearest(rig, v, p.sources)]
        depths.append(depth_map(cam, grey[v], masks[v], src, p).depth)
    seconds["depth"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    fused, owned = fuse(cams, depths, p, seen=masks)
    seconds["fuse"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    m = mesh(cams, colour, fused, owned, p)
    seconds["mesh"] = time.perf_counter() - t2
    if len(m.faces) == 0:
        raise GeometryError("background: no surface that two views agree on; check the calibration "
                            "(`appliance doctor`), the light, and that the views overlap")
    return BackgroundCapture(m, cams, fused, seconds)


def save_background(capture: BackgroundCapture | trimesh.Trimesh, path: str | Path) -> Path:
    """Write the mesh as GLB (texture inside), atomically: a daemon watching the file never
    reads half of it."""
    m = capture.mesh if isinstance(capture, BackgroundCapture) else capture
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise GeometryError(f"background: {path}: name a .glb file (one file holds the mesh and its texture)")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(m.export(file_type="glb"))
    tmp.replace(path)
    return path
