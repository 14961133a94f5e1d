"""COCO keypoints JSON in and out (the format most labelling tools export: CVAT, Label Studio,
Roboflow, makesense).

Categories are matched by name: ``grasper`` and ``bean``, each with the skeleton's keypoints in
its order (``skeleton.KEYPOINTS``; a bean puts its centre in every slot, or only in the ones it
labels), and ``marker``, a mask-only category for the shaft's labelling band (``skeleton.MARKER``;
its annotations make the image's marker mask). Keypoint visibility is COCO's: 0 not labelled
(outside the image), 1 labelled but occluded, 2 visible. Masks come as polygons or as RLE,
uncompressed (``counts`` a list) or compressed (a string), as pycocotools writes it; they are
written as compressed RLE, which gives every mask back pixel for pixel. The RLE codec is here
(pycocotools' algorithm, in numpy) so a box PC needs no extra package; the tests check it
against pycocotools.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from appliance.lab.labels_io import (DatasetError, Label, LabelledImage, check, check_image_file, export_images,
                                     unique_names)
from appliance.skeleton import BEAN, CLASSES, GRASPER, KEYPOINTS, MARKER

# 1-based keypoint pairs drawn as the grasper's skeleton in a labelling tool
GRASPER_EDGES = [[KEYPOINTS.index(a) + 1, KEYPOINTS.index(b) + 1]
                 for a, b in (("jaw_a", "wrist"), ("jaw_b", "wrist"), ("wrist", "shaft"))]


# ------------------------------------------------------------------------ RLE

def rle_encode(mask: np.ndarray) -> dict:
    """(H, W) bool -> COCO compressed RLE ``{"size": [H, W], "counts": str}``."""
    h, w = mask.shape
    flat = np.asarray(mask, bool).ravel(order="F")
    edges = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate([[0], edges, [flat.size]]))
    if flat.size and flat[0]:
        counts = np.concatenate([[0], counts])                       # runs start with zeros
    return {"size": [int(h), int(w)], "counts": _counts_to_string(counts.astype(np.int64))}


def _counts_to_string(counts: np.ndarray) -> str:
    out = []
    for i, c in enumerate(counts):
        x = int(c) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            ch = x & 0x1F
            x >>= 5
            more = x != -1 if ch & 0x10 else x != 0
            if more:
                ch |= 0x20
            out.append(chr(ch + 48))
    return "".join(out)


def _counts_from_string(s: str) -> list[int]:
    counts: list[int] = []
    p = 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_decode(rle: dict) -> np.ndarray:
    """COCO RLE (compressed or not) -> (H, W) bool. ValueError if the runs do not cover H x W."""
    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    counts = _counts_from_string(counts) if isinstance(counts, str) else [int(c) for c in counts]
    if any(c < 0 for c in counts) or sum(counts) != h * w:
        raise ValueError(f"its runs cover {sum(counts)} pixels, not {h} x {w}")
    values = np.zeros(len(counts), bool)
    values[1::2] = True
    return np.repeat(values, counts).reshape((h, w), order="F")


def polygons_to_mask(polygons: list, width: int, height: int) -> np.ndarray:
    """COCO polygons (lists of x0 y0 x1 y1 ...) -> (H, W) bool, filled as OpenCV fills them."""
    mask = np.zeros((height, width), np.uint8)
    for poly in polygons:
        pts = np.asarray(poly, float).reshape(-1, 2)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return mask > 0


# ------------------------------------------------------------------------ reading

def read_coco(path: Path, images: Path | None = None) -> list[LabelledImage]:
    """A COCO keypoints file's images and objects, checked. ``images``: the folder that
    ``file_name`` is relative to (default: ``images/`` beside the file if there is one, else
    the file's folder)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read it ({exc})") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or not {"images", "annotations", "categories"} <= doc.keys():
        raise DatasetError(f"{path}: not a COCO file (it needs images, annotations and categories)")
    root = Path(images) if images else (path.parent / "images" if (path.parent / "images").is_dir() else path.parent)
    cats = _categories(doc["categories"], path)
    by_image: dict[int, list[dict]] = {}
    for ann in doc["annotations"]:
        by_image.setdefault(ann.get("image_id"), []).append(ann)
    known = {im.get("id") for im in doc["images"]}
    for image_id, anns in by_image.items():
        if image_id not in known:
            raise DatasetError(f"{path}: annotation {anns[0].get('id')} is of image_id {image_id}, "
                               "which the file's images do not list")
    items = []
    for im in doc["images"]:
        name = Path(str(im.get("file_name", ""))).name
        try:
            W, H = int(im["width"]), int(im["height"])
        except (KeyError, TypeError, ValueError):
            raise DatasetError(f"{path}: image {name!r} (id {im.get('id')}) has no width and height") from None
        labels, marker = [], None
        for ann in by_image.get(im.get("id"), []):
            cat = cats.get(ann.get("category_id"))
            label = f"annotation {ann.get('id')}"
            if cat is None:
                raise DatasetError(f"{path}: image {name!r}, {label}: category_id {ann.get('category_id')} "
                                   "is not in the file's categories")
            mask = _segmentation(ann.get("segmentation"), W, H, f"{path}: image {name!r}, {label} ({cat})")
            if cat == MARKER:
                if mask is not None:
                    marker = mask if marker is None else marker | mask
                continue
            x, y, bw, bh = (float(v) for v in ann.get("bbox", [0, 0, 0, 0]))
            kp = np.asarray(ann.get("keypoints", []), float)
            labels.append(Label(CLASSES.index(cat), np.array([x, y, x + bw, y + bh]), kp, mask, label))
        items.append(check(LabelledImage(name, root / str(im.get("file_name", "")), W, H, tuple(labels),
                                         marker, str(path))))
    unique_names(items)
    for it in items:
        check_image_file(it)
    return items


def _categories(categories: list, path: Path) -> dict[int, str]:
    """category id -> grasper, bean or marker; DatasetError for others or a wrong skeleton."""
    out = {}
    for c in categories:
        name = c.get("name")
        if name not in (*CLASSES, MARKER):
            raise DatasetError(f"{path}: category {name!r} (id {c.get('id')}) is not one of "
                               f"{', '.join(CLASSES)} or {MARKER}; rename it, or drop its annotations")
        kps = list(c.get("keypoints", []))
        if name != MARKER and kps != list(KEYPOINTS):
            raise DatasetError(f"{path}: category {name!r} (id {c.get('id')}) has keypoints {kps}; the "
                               f"skeleton is {list(KEYPOINTS)}, {len(KEYPOINTS)} in this order")
        out[c.get("id")] = name
    return out


def _segmentation(seg, W: int, H: int, at: str) -> np.ndarray | None:
    """An annotation's mask (H, W) bool, or None where it has none."""
    if seg is None or seg == [] or seg == {}:
        return None
    if isinstance(seg, dict):
        size = [int(v) for v in seg.get("size", [])]
        if size != [H, W]:
            raise DatasetError(f"{at}: mask is {size[1] if len(size) == 2 else '?'}x"
                               f"{size[0] if len(size) == 2 else '?'}, the image is {W}x{H}")
        try:
            return rle_decode(seg)
        except (ValueError, TypeError, IndexError) as exc:
            raise DatasetError(f"{at}: RLE mask is corrupt: {exc}") from None
    if isinstance(seg, list):
        for poly in seg:
            pts = np.asarray(poly, float)
            if pts.size < 6 or pts.size % 2:
                raise DatasetError(f"{at}: a polygon needs 3 or more x, y points, got {pts.size} numbers")
            pts = pts.reshape(-1, 2)
            bad = (pts[:, 0] < -0.5) | (pts[:, 0] > W + 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > H + 0.5)
            if bad.any():
                x, y = pts[np.argmax(bad)]
                raise DatasetError(f"{at}: polygon point ({x:.1f}, {y:.1f}) is outside the {W}x{H} image")
        return polygons_to_mask(seg, W, H)
    raise DatasetError(f"{at}: segmentation is neither polygons nor RLE")


# ------------------------------------------------------------------------ writing

def coco_document(items: list[LabelledImage], file_names: list[str] | None = None,
                  extra: list[list[dict]] | None = None) -> dict:
    """A COCO keypoints document of ``items``. file_names: each image's ``file_name`` (default its
    name); extra: per image, per label, fields to add to its annotation (pre-labels' provenance)."""
    cats = [{"id": 1, "name": CLASSES[GRASPER], "supercategory": "tool", "keypoints": list(KEYPOINTS),
             "skeleton": GRASPER_EDGES},
            {"id": 2, "name": CLASSES[BEAN], "supercategory": "object", "keypoints": list(KEYPOINTS),
             "skeleton": []},
            {"id": 3, "name": MARKER, "supercategory": "tool", "keypoints": [], "skeleton": []}]
    cat_of = {GRASPER: 1, BEAN: 2}
    images, anns = [], []
    for i, it in enumerate(items, start=1):
        images.append({"id": i, "file_name": file_names[i - 1] if file_names else it.name,
                       "width": it.width, "height": it.height})
        for j, lab in enumerate(it.labels):
            x0, y0, x1, y1 = (float(v) for v in lab.box)
            kp = np.asarray(lab.keypoints, float)
            ann = {"id": len(anns) + 1, "image_id": i, "category_id": cat_of[lab.cls],
                   "bbox": [x0, y0, x1 - x0, y1 - y0], "iscrowd": 0,
                   "area": float(lab.mask.sum()) if lab.mask is not None else (x1 - x0) * (y1 - y0),
                   "keypoints": [float(v) if k % 3 < 2 else int(v) for k, v in enumerate(kp.ravel())],
                   "num_keypoints": int((kp[:, 2] > 0).sum()),
                   "segmentation": rle_encode(lab.mask) if lab.mask is not None else []}
            if extra:
                ann.update(extra[i - 1][j])
            anns.append(ann)
        if it.marker is not None and it.marker.any():
            ys, xs = np.nonzero(it.marker)
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": 3,
                         "bbox": [float(xs.min()), float(ys.min()), float(xs.max() + 1 - xs.min()),
                                  float(ys.max() + 1 - ys.min())],
                         "iscrowd": 0, "area": float(it.marker.sum()), "keypoints": [], "num_keypoints": 0,
                         "segmentation": rle_encode(it.marker)})
    return {"info": {"description": "EasyVis appliance dataset (appliance dataset export)"},
            "images": images, "annotations": anns, "categories": cats}


def export_coco(items: list[LabelledImage], out: Path) -> Path:
    """``out``/annotations.json and the images in ``out``/images/; returns the JSON's path."""
    out = export_images(items, out)
    path = out / "annotations.json"
    path.write_text(json.dumps(coco_document(items)))
    return path
