"""The grasper's jaw model: both jaw tips from the wrist, the shaft axis and the 2D tips.

A grasper's jaws are rigid, of a known length, and open symmetrically about the shaft
axis in a plane that contains it (a double-action grasper; the simulated tool of
sim/meshes.py is built so). Once the wrist and the shaft direction are known, the two tips
have two unknowns left: the roll of the jaw plane about the axis and the half opening.
Triangulating each tip on its own spends six unknowns on what the detector gets worst
(tips a few px across); this fits the two to every view's 2D tips at once, by grid search
then two finer grids, with each view's cost the better of its two jaw orders (the detector
does not order them) and clipped, so a view with a wrong tip cannot pull the fit.

Shapes: V views; ``uv`` (V, 2, 2) undistorted px of the two tips (NaN = not seen),
``P`` (V, 3, 4).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .triangulate import project

ROLL_STEP_DEG = 4.0
HALF_STEP_DEG = 1.5


@dataclass(frozen=True)
class JawFit:
    """tips_mm (2, 3) named as the input's tips in most views; opening_deg; swap (V,) the
    views whose two tips match the model's the other way round; cost (clipped, weighted px)."""

    tips_mm: np.ndarray
    opening_deg: float
    swap: np.ndarray
    cost: float


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) orthogonal to the unit axis and to each other."""
    a = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def tips(wrist: np.ndarray, axis: np.ndarray, length_mm: float, roll: np.ndarray,
         half: np.ndarray) -> np.ndarray:
    """(G,) roll and half-opening (radians) -> (G, 2, 3) tips. ``axis`` (3,) unit, shaft ->
    wrist: the closed jaws continue along it."""
    e1, e2 = _basis(axis)
    side = np.cos(roll)[:, None] * e1 + np.sin(roll)[:, None] * e2              # (G, 3)
    along = (np.cos(half)[:, None] * axis) * length_mm
    out = np.sin(half)[:, None] * side * length_mm
    return wrist + np.stack([along + out, along - out], axis=1)


def _costs(P, uv, w, X, cap_px):
    """Hypotheses X (G, 2, 3) -> clipped weighted cost (G,) and whether each view's better
    order swaps the tips (G, V)."""
    G = len(X)
    p = project(P, X.reshape(-1, 3)).reshape(len(P), G, 2, 2).transpose(1, 0, 2, 3)  # (G, V, 2, 2)
    d = np.linalg.norm(p[:, :, :, None] - uv[None, :, None], axis=-1)             # (G, V, tip, obs)
    d = np.where(np.isfinite(d), np.minimum(d, cap_px), np.nan)
    straight = np.stack([d[..., 0, 0], d[..., 1, 1]], axis=-1)
    swapped = np.stack([d[..., 1, 0], d[..., 0, 1]], axis=-1)
    cs, cw = np.nansum(straight, axis=-1), np.nansum(swapped, axis=-1)              # (G, V)
    return (np.minimum(cs, cw) * w).sum(axis=1), cw < cs


def fit_jaws(P: np.ndarray, uv: np.ndarray, w: np.ndarray, wrist: np.ndarray, axis: np.ndarray,
             length_mm: float, max_opening_deg: float = 90.0, cap_px: float = 30.0) -> JawFit | None:
    """Fit the jaw model; None if fewer than two views see a tip or wrist/axis are unknown.
    ``w`` (V,) the views' jaw confidence (0 = ignore)."""
    seen = np.isfinite(uv).all(axis=-1).any(axis=-1) & (w > 0)
    if seen.sum() < 2 or not (np.isfinite(wrist).all() and np.isfinite(axis).all()):
        return None
    P, uv, w = P[seen], uv[seen], w[seen]
    hmax = np.radians(max_opening_deg) / 2
    rs, hs = np.radians(ROLL_STEP_DEG), np.radians(HALF_STEP_DEG)
    roll, half = np.meshgrid(np.arange(0, np.pi, rs), np.arange(0, hmax + hs / 2, hs), indexing="ij")
    roll, half = roll.ravel(), half.ravel()
    for _ in range(3):       # coarse grid, then two finer ones around the best
        c, swap = _costs(P, uv, w, tips(wrist, axis, length_mm, roll, half), cap_px)
        b = int(np.argmin(c))
        r0, h0 = roll[b], half[b]
        rs, hs = rs / 4, hs / 4
        dr, dh = np.meshgrid(np.arange(-4, 5) * rs, np.arange(-4, 5) * hs, indexing="ij")
        roll, half = r0 + dr.ravel(), np.clip(h0 + dh.ravel(), 0, hmax)
    X = tips(wrist, axis, length_mm, np.array([r0]), np.array([h0]))[0]
    # name the tips as most views do (the reconstruction resolved their order already)
    s = swap[b]
    if (s * w).sum() > ((~s) * w).sum():
        X, s = X[[1, 0]], ~s
    full = np.zeros(len(seen), bool)
    full[seen] = s
    return JawFit(X, float(np.degrees(2 * h0)), full, float(c[b]))
