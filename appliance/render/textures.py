"""Procedural textures (no files to download): box floors and substitution backgrounds."""
from __future__ import annotations

import cv2
import numpy as np

N_FLOORS = 8


def _noise(rng: np.random.Generator, size: int, scale: int) -> np.ndarray:
    small = rng.random((max(2, size // scale), max(2, size // scale))).astype(np.float32)
    return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)


def texture(kind: int, size: int = 512, seed: int = 0) -> np.ndarray:
    """(size, size, 3) uint8 RGB texture; ``kind`` picks the pattern family."""
    rng = np.random.default_rng(seed * 101 + kind)
    base = rng.uniform(0.15, 0.85, 3)
    n = 0.6 * _noise(rng, size, 8) + 0.4 * _noise(rng, size, 64)
    img = base[None, None, :] * (0.75 + 0.5 * n[..., None])
    family = kind % 4
    yy, xx = np.mgrid[0:size, 0:size]
    if family == 1:  # grid of a training mat
        step = rng.integers(24, 64)
        lines = ((xx % step) < 2) | ((yy % step) < 2)
        img[lines] *= 0.45
    elif family == 2:  # pegboard holes
        step = rng.integers(28, 56)
        d = np.hypot((xx % step) - step / 2, (yy % step) - step / 2)
        img[d < step / 6] *= 0.25
    elif family == 3:  # tissue-like blotches
        blot = _noise(rng, size, 24)
        tint = rng.uniform(0.3, 1.0, 3)
        img = img * (1 - 0.5 * blot[..., None]) + 0.5 * blot[..., None] * tint
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def random_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 BGR background for the paper's background substitution."""
    tex = texture(int(rng.integers(0, 64)), 512, seed=int(rng.integers(1 << 30)))
    tex = cv2.resize(tex, (width, height), interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        tex = cv2.GaussianBlur(tex, (0, 0), rng.uniform(0.5, 3))
    return np.ascontiguousarray(tex[..., ::-1])
