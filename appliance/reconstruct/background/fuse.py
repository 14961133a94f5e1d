"""Depth maps of several views -> one textured mesh of the box in the rig frame.

1. consistency: a view's depth is kept where at least ``consistent_views`` other views' depth
   maps agree with it (the point projected into them lands on their surface within
   ``consistency`` of its depth); the kept depth is the mean of the agreeing ones;
2. ownership: each surface point belongs to the view that sees it at the finest scale
   (the fewest millimetres a pixel), so the views' patches tile the surface instead of
   lying over one another; a patch reaches one mesh cell past its edge, closing the seams;
3. guess (``fill_unmatched``): what is still unknown in a view gets a depth spread in from
   around it, set ``fill_push`` behind, and is that view's to draw: a flat wall matches at
   any depth but still has a colour, and a measured surface of another view stays in front;
4. mesh: per view a grid of vertices every ``grid_px`` pixels, two triangles a cell unless
   the cell spans a depth discontinuity; the texture is the views' images side by side
   (an atlas), each vertex's uv the pixel it came from, so the texture keeps the images'
   full resolution whatever the grid.

Shapes: V views; depth maps (V, H, W) float32 mm, NaN where unknown; images (V, H, W, 3)
uint8 BGR, undistorted to the cameras' pinhole K.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import trimesh

from appliance.config.background import Background
from appliance.geometry.rig import Camera


def _points(cam: Camera, depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) world points of a depth map (NaN where it is)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(cam.K).T.astype(np.float32)
    Xc = rays * depth[..., None]
    return (Xc - cam.t.astype(np.float32)) @ cam.R.astype(np.float32)


def _in_view(cam: Camera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel x, y maps and depth of world points (H, W, 3) in ``cam`` (pinhole)."""
    Xc = X @ cam.R.T.astype(np.float32) + cam.t.astype(np.float32)
    z = Xc[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        x = cam.K[0, 0] * Xc[..., 0] / z + cam.K[0, 2]
        y = cam.K[1, 1] * Xc[..., 1] / z + cam.K[1, 2]
    bad = ~(z > 0)
    x[bad], y[bad] = -1e4, -1e4
    return x.astype(np.float32), y.astype(np.float32), z


def fuse(cameras: list[Camera], depths: list[np.ndarray], p: Background,
         seen: list[np.ndarray] | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(fused depth maps, ownership masks), one per view: depths that enough other views agree
    with, averaged over them; True where this view is the one to texture that point. ``seen``:
    per view (H, W) bool, where its image shows the box (a guess goes nowhere else)."""
    V = len(cameras)
    fused, owned = [], []
    scale = [d / c.K[0, 0] for c, d in zip(cameras, depths)]       # mm a pixel
    for r, (cam, depth) in enumerate(zip(cameras, depths)):
        X = _points(cam, depth)
        total = np.nan_to_num(depth).astype(np.float64)
        count = np.isfinite(depth).astype(np.int32)
        agree = np.zeros(depth.shape, np.int32)
        finest = np.where(np.isfinite(depth), depth / cam.K[0, 0], np.inf)
        finest_view = np.full(depth.shape, r, np.int32)
        for s in range(V):
            if s == r:
                continue
            x, y, z = _in_view(cameras[s], X)
            there = cv2.remap(depths[s], x, y, cv2.INTER_LINEAR, borderValue=np.nan)
            ok = np.abs(there - z) <= p.consistency * z
            # the agreeing view's surface point, back in this view: its depth here
            Xs = _points_at(cameras[s], x, y, there)
            zr = (Xs @ cam.R[2].astype(np.float32)) + np.float32(cam.t[2])
            ok &= np.isfinite(zr)
            total[ok] += zr[ok]
            count[ok] += 1
            agree += ok
            sc = cv2.remap(scale[s], x, y, cv2.INTER_NEAREST, borderValue=np.inf)
            better = ok & ((sc < finest) | ((sc == finest) & (s < finest_view)))
            finest = np.where(better, sc, finest)
            finest_view = np.where(better, s, finest_view)
        keep = np.isfinite(depth) & (agree >= p.consistent_views)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(keep, total / np.maximum(count, 1), np.nan).astype(np.float32)
        d, filled = tidy(d, p.min_patch_px, p.max_hole_px)
        own = keep & (finest_view == r)
        # a filled hole is this view's where the view owns the surface around it
        own |= filled & cv2.dilate(own.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        if p.fill_unmatched and np.isfinite(d).any():
            d, guessed = guess(d, p.fill_push, None if seen is None else seen[r])
            own |= guessed
        fused.append(d)
        owned.append(own)
    return fused, owned


def guess(depth: np.ndarray, push: float, seen: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``depth`` with every pixel still unknown given one from around it (inverse depth spread
    inward from the known rim), set ``push`` farther back so that a surface another view did
    measure is drawn in front of it; and the mask of the guessed pixels. A flat wall, which
    matches at any depth, then still shows its colour, at about the depth where the floor meets
    it; a cup's unmatched side is painted over the floor behind it."""
    known = np.isfinite(depth)
    inv = _fill_inverse(depth, known, ~known)
    guessed = ~known & (inv > 0)
    if seen is not None:          # never where the view saw only a tool: its colour is unknown
        guessed &= seen
    with np.errstate(divide="ignore"):
        out = np.where(known, depth, np.where(guessed, (1.0 + push) / np.where(guessed, inv, 1.0), np.nan))
    return out.astype(np.float32), guessed


def _fill_inverse(depth: np.ndarray, known: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """(H, W) inverse depth (1/mm) of ``depth`` where ``known``, spread into ``holes`` (0 where
    nothing reached). OpenCV's inpainting in 1/m: Telea's is noisy on a float image (a constant
    comes back +-10%) and worse at 1/mm scale; Navier-Stokes keeps a constant and a gradient."""
    inv = np.where(known, 1000.0 / np.where(known, depth, 1.0), 0.0).astype(np.float32)
    return cv2.inpaint(inv, holes.astype(np.uint8), 3, cv2.INPAINT_NS) / 1000.0


def tidy(depth: np.ndarray, min_patch_px: int, max_hole_px: int) -> tuple[np.ndarray, np.ndarray]:
    """``depth`` with islands under ``min_patch_px`` pixels dropped (what agrees by chance) and
    holes up to ``max_hole_px`` pixels filled from their rim (what failed to match by chance);
    and the (H, W) bool mask of the filled pixels."""
    ok = np.isfinite(depth)
    if min_patch_px > 0:
        n, labels, stats, _ = cv2.connectedComponentsWithStats(ok.astype(np.uint8), connectivity=4)
        small = stats[:, cv2.CC_STAT_AREA] < min_patch_px
        small[0] = False
        ok &= ~small[labels]
    filled = np.zeros(ok.shape, bool)
    if max_hole_px > 0 and ok.any():
        n, labels, stats, _ = cv2.connectedComponentsWithStats((~ok).astype(np.uint8), connectivity=4)
        hole = stats[:, cv2.CC_STAT_AREA] <= max_hole_px
        hole[labels[0, 0]] = hole[labels[0, 0]] and ok[0, 0]    # never the open region outside
        filled = hole[labels] & ~ok
        if filled.any():
            inv = _fill_inverse(depth, ok, filled)
            with np.errstate(divide="ignore"):
                depth = np.where(ok | filled, 1.0 / np.where(ok | filled, inv, 1.0), np.nan)
                depth[filled & ~(inv > 0)] = np.nan
    return np.where(ok | filled, depth, np.nan).astype(np.float32), filled & np.isfinite(depth)


def _points_at(cam: Camera, x: np.ndarray, y: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points at pixels (x, y) of ``cam`` with ``depth`` (all (H, W))."""
    K_inv = np.linalg.inv(cam.K).astype(np.float32)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1) @ K_inv.T
    return (rays * depth[..., None] - cam.t.astype(np.float32)) @ cam.R.astype(np.float32)


def atlas_layout(V: int, size: tuple[int, int]) -> tuple[int, int]:
    """(columns, rows) of the texture atlas of V images of ``size`` (w, h): about square."""
    w, h = size
    cols = max(1, round(math.sqrt(V * h / w)))
    return cols, math.ceil(V / cols)


def mesh(cameras: list[Camera], images: list[np.ndarray], depths: list[np.ndarray],
         owned: list[np.ndarray], p: Background) -> trimesh.Trimesh:
    """One mesh (rig frame, mm) of the views' patches, textured with their images."""
    from PIL import Image

    h, w = depths[0].shape
    cols, rows = atlas_layout(len(cameras), (w, h))
    atlas = np.zeros((rows * h, cols * w, 3), np.uint8)
    g = p.grid_px
    verts, uvs, faces = [], [], []
    base = 0
    for i, (cam, image, depth, own) in enumerate(zip(cameras, images, depths, owned)):
        r0, c0 = (i // cols) * h, (i % cols) * w
        atlas[r0:r0 + h, c0:c0 + w] = image[..., ::-1]
        ys, xs = np.arange(0, h, g), np.arange(0, w, g)
        d = depth[np.ix_(ys, xs)]
        o = own[np.ix_(ys, xs)]
        gy, gx = np.meshgrid(ys, xs, indexing="ij")
        idx = np.full(d.shape, -1, np.int64)
        ok = np.isfinite(d)
        idx[ok] = np.arange(ok.sum()) + base
        # a cell's four corners a, b (right), c (below), e (below right)
        a, b, c, e = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        da, db, dc, de = d[:-1, :-1], d[:-1, 1:], d[1:, :-1], d[1:, 1:]
        with np.errstate(invalid="ignore"):
            lo = np.fmin(np.fmin(da, db), np.fmin(dc, de))
            hi = np.fmax(np.fmax(da, db), np.fmax(dc, de))
            smooth = (hi - lo) <= p.max_jump * lo
        mine = o[:-1, :-1] | o[:-1, 1:] | o[1:, :-1] | o[1:, 1:]
        cell = smooth & mine & (a >= 0) & (b >= 0) & (c >= 0) & (e >= 0)
        if cell.any():
            faces.append(np.concatenate([np.stack([a[cell], c[cell], b[cell]], axis=1),
                                         np.stack([b[cell], c[cell], e[cell]], axis=1)]))
        verts.append(_points(cam, depth)[np.ix_(ys, xs)][ok])
        px, py = gx[ok].astype(float), gy[ok].astype(float)
        uvs.append(np.stack([(c0 + px + 0.5) / atlas.shape[1],
                             1.0 - (r0 + py + 0.5) / atlas.shape[0]], axis=1))
        base += int(ok.sum())
    if not faces:
        return trimesh.Trimesh()
    V_ = np.concatenate(verts).astype(np.float64)
    F = np.concatenate(faces)
    used = np.unique(F)
    remap = np.full(len(V_), -1, np.int64)
    remap[used] = np.arange(len(used))
    visual = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs)[used], image=Image.fromarray(atlas))
    return trimesh.Trimesh(V_[used], remap[F], visual=visual, process=False)
