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
         half: np.ndarray, basis=None) -> np.ndarray:
    """(G,) roll and half-opening (radians) -> (G, 2, 3) tips. ``axis`` (3,) unit, shaft ->
    wrist: the closed jaws continue along it."""
    e1, e2 = _basis(axis) if basis is None else basis
    side = np.cos(roll)[:, None] * e1 + np.sin(roll)[:, None] * e2              # (G, 3)
    along = (np.cos(half)[:, None] * axis) * length_mm
    out = np.sin(half)[:, None] * side * length_mm
    return wrist + np.stack([along + out, along - out], axis=1)


def _costs(P, uv, w, X, cap_px):
    """Hypotheses X (G, 2, 3) -> clipped weighted cost (G,) and whether each view's better
    order swaps the tips (G, V)."""
    G = len(X)
    h = X.reshape(-1, 3) @ P[:, :, :3].transpose(0, 2, 1) + P[:, None, :, 3]         # (V, 2G, 3)
    p = (h[..., :2] / h[..., 2:]).reshape(len(P), G, 2, 2).transpose(1, 0, 2, 3)     # (G, V, 2, 2)
    d = np.linalg.norm(p[:, :, :, None] - uv[None, :, None], axis=-1)             # (G, V, tip, obs)
    d = np.where(np.isfinite(d), np.minimum(d, cap_px), np.nan)
    straight = np.stack([d[..., 0, 0], d[..., 1, 1]], axis=-1)
    swapped = np.stack([d[..., 1, 0], d[..., 0, 1]], axis=-1)
    cs, cw = np.nansum(straight, axis=-1), np.nansum(swapped, axis=-1)              # (G, V)
    return (np.minimum(cs, cw) * w).sum(axis=1), cw < cs


def start(wrist: np.ndarray, axis: np.ndarray, tips_mm: np.ndarray) -> tuple[float, float] | None:
    """Roll and half opening (radians) nearest two 3D tips (2, 3), e.g. triangulated one by
    one; None if they are unknown."""
    if not np.isfinite(tips_mm).all():
        return None
    r = tips_mm - wrist
    along = r @ axis
    side = (r[0] - r[1]) / 2 - ((along[0] - along[1]) / 2) * axis
    e1, e2 = _basis(axis)
    half = float(np.arctan2(np.linalg.norm(side), max(along.mean(), 1e-6)))
    return float(np.arctan2(side @ e2, side @ e1) % np.pi), half


def fit_jaws(P: np.ndarray, uv: np.ndarray, w: np.ndarray, wrist: np.ndarray, axis: np.ndarray,
             length_mm: float, max_opening_deg: float = 90.0, cap_px: float = 30.0,
             init: tuple[float, float] | None = None) -> JawFit | None:
    """Fit the jaw model; None if fewer than two views see a tip or wrist/axis are unknown.
    ``w`` (V,) the views' jaw confidence (0 = ignore). ``init`` (roll, half) from ``start``:
    search around it (81 hypotheses twice, +-16 deg of roll, +-6 deg of half opening)
    instead of over every roll and opening (1400 and more), unless that fits worse than
    ``cap_px`` / 3 a tip on average."""
    seen = np.isfinite(uv).all(axis=-1).any(axis=-1) & (w > 0)
    if seen.sum() < 2 or not (np.isfinite(wrist).all() and np.isfinite(axis).all()):
        return None
    P, uv, w = P[seen], uv[seen], w[seen]
    hmax = np.radians(max_opening_deg) / 2
    if init is not None:
        fit = _search(P, uv, w, wrist, axis, length_mm, hmax, cap_px, init, levels=2)
        n_tips = (np.isfinite(uv).all(axis=-1).sum(axis=-1) * w).sum()
        if fit[2] <= cap_px / 3 * n_tips:
            return _result(fit, seen, w)
    return _result(_search(P, uv, w, wrist, axis, length_mm, hmax, cap_px, None, levels=3), seen, w)


def _search(P, uv, w, wrist, axis, length_mm, hmax, cap_px, init, levels):
    """Grid search: every roll and opening (init None) or 9x9 around init, then finer grids
    around the best. Returns (tips (2, 3), half, cost, swap (V,))."""
    rs, hs = np.radians(ROLL_STEP_DEG), np.radians(HALF_STEP_DEG)
    basis = _basis(axis)
    if init is None:
        roll, half = np.meshgrid(np.arange(0, np.pi, rs), np.arange(0, hmax + hs / 2, hs), indexing="ij")
    else:
        dr, dh = np.meshgrid(np.arange(-4, 5) * rs, np.arange(-4, 5) * hs, indexing="ij")
        roll, half = init[0] + dr, np.clip(init[1] + dh, 0, hmax)
    roll, half = roll.ravel(), half.ravel()
    for _ in range(levels):     # the grid, then finer ones around the best
        c, swap = _costs(P, uv, w, tips(wrist, axis, length_mm, roll, half, basis), cap_px)
        b = int(np.argmin(c))
        r0, h0 = roll[b], half[b]
        rs, hs = rs / 4, hs / 4
        dr, dh = np.meshgrid(np.arange(-4, 5) * rs, np.arange(-4, 5) * hs, indexing="ij")
        roll, half = r0 + dr.ravel(), np.clip(h0 + dh.ravel(), 0, hmax)
    return tips(wrist, axis, length_mm, np.array([r0]), np.array([h0]), basis)[0], h0, float(c[b]), swap[b]


def _result(fit, seen: np.ndarray, w: np.ndarray) -> JawFit:
    X, h0, cost, s = fit
    # name the tips as most views do (the reconstruction resolved their order already)
    if (s * w).sum() > ((~s) * w).sum():
        X, s = X[[1, 0]], ~s
    full = np.zeros(len(seen), bool)
    full[seen] = s
    return JawFit(X, float(np.degrees(2 * h0)), full, cost)
