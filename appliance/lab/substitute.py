"""The paper's substitutions on any split with masks: imported real images get them as the
simulator's do (dataset.synth), so M4 training and the S1-S4 validation work on a real set.

- marker substitution: the marker band inpainted with the rod's texture (dataset.substitute_marker);
- background substitution: everything that is no object's replaced by a random texture
  (dataset.substitute_background).

``augment`` adds substituted copies beside a training split's images (``sub<k>_<stem>``, same
labels and masks); ``variants`` makes S2, S3 and S4 of a validation split S1. An image without
an object mask is left as it is (it still trains as a plain image); one without a marker mask
gets only background substitution.
"""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import cv2
import numpy as np

from appliance.lab.dataset import VARIANTS, substitute_background, substitute_marker
from appliance.lab.labels_io import IMAGE_SUFFIXES, DatasetError, mask_split

JPEG_QUALITY = 93   # as dataset.synth writes its images
COPY = re.compile(r"sub\d+_")   # the name of a copy augment made


def _sources(data: Path, split: str):
    """(image path, object mask, marker mask or None) of every image of a split that has an
    object mask; and how many had none."""
    img_dir, masks = Path(data) / "images" / split, mask_split(data, split)
    if not img_dir.is_dir():
        raise DatasetError(f"{data}: no split {split!r} (no folder {img_dir})")
    out, unmasked = [], 0
    for img in sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        if COPY.match(img.name):
            continue                                     # a copy made here before
        obj = masks / f"{img.stem}_object.png"
        if not obj.exists():
            unmasked += 1
            continue
        marker = masks / f"{img.stem}_marker.png"
        out.append((img, cv2.imread(str(obj), cv2.IMREAD_GRAYSCALE),
                    cv2.imread(str(marker), cv2.IMREAD_GRAYSCALE) > 0 if marker.exists() else None))
    return out, unmasked


def substituted(image: np.ndarray, objects: np.ndarray, marker: np.ndarray | None, sub_marker: bool,
                sub_background: bool, rng: np.random.Generator) -> np.ndarray:
    """``image`` (H, W, 3) BGR with the marker and/or background substituted."""
    if sub_marker and marker is not None:
        image = substitute_marker(image, marker)
    if sub_background:
        image = substitute_background(image, objects, rng)
    return image


def _link(src: Path, dst: Path) -> None:
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def augment(data: Path, split: str = "train", copies: int = 1, seed: int = 0,
            p: tuple[float, float] = (0.7, 0.5)) -> dict:
    """``copies`` substituted copies of each masked image of ``split``: marker substituted with
    probability p[0] (where there is a marker), background with p[1], and always one of the two."""
    data = Path(data)
    sources, unmasked = _sources(data, split)
    rng = np.random.default_rng(seed)
    counts = {"images": len(sources), "unmasked": unmasked, "copies": 0, "marker": 0, "background": 0}
    masks = mask_split(data, split)
    for img_path, objects, marker in sources:
        image = cv2.imread(str(img_path))
        for k in range(copies):
            sub_m = marker is not None and marker.any() and rng.random() < p[0]
            sub_b = rng.random() < p[1] or not sub_m
            out = substituted(image, objects, marker, sub_m, sub_b, rng)
            stem = f"sub{k}_{img_path.stem}"
            cv2.imwrite(str(img_path.parent / f"{stem}.jpg"), out, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            lab = data / "labels" / split / f"{img_path.stem}.txt"
            if lab.exists():
                shutil.copyfile(lab, data / "labels" / split / f"{stem}.txt")
            for suffix in ("object", "marker"):
                src = masks / f"{img_path.stem}_{suffix}.png"
                if src.exists():
                    _link(src, masks / f"{stem}_{suffix}.png")
            counts["copies"] += 1
            counts["marker"] += bool(sub_m)
            counts["background"] += bool(sub_b)
    return counts


def variants(data: Path, source: str = "S1", seed: int = 10_000) -> dict:
    """S2 (marker), S3 (background) and S4 (both substituted) from validation split ``source``,
    with its labels; images without masks are copied as they are, so every variant has them all."""
    data = Path(data)
    sources, unmasked = _sources(data, source)
    masked = {p.name for p, _, _ in sources}
    img_dir = data / "images" / source
    for name in VARIANTS:
        if name == source:
            continue
        for sub in ("images", "labels"):
            (data / sub / name).mkdir(parents=True, exist_ok=True)
    for n, img_path in enumerate(sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)):
        entry = next(((o, m) for p, o, m in sources if p == img_path), None) if img_path.name in masked else None
        image = cv2.imread(str(img_path)) if entry else None
        for name, (sub_m, sub_b) in VARIANTS.items():
            if name == source:
                continue
            lab = data / "labels" / source / f"{img_path.stem}.txt"
            if lab.exists():
                shutil.copyfile(lab, data / "labels" / name / lab.name)
            if entry is None:
                shutil.copyfile(img_path, data / "images" / name / img_path.name)
                continue
            out = substituted(image, entry[0], entry[1], sub_m, sub_b, np.random.default_rng(seed + n))
            cv2.imwrite(str(data / "images" / name / f"{img_path.stem}.jpg"), out,
                        [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return {"images": len(masked) + unmasked, "substituted": len(masked), "unmasked": unmasked}
