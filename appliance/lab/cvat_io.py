"""CVAT for images 1.1 (XML) in and out: the labelling tool this project reads natively.

Why CVAT and not Label Studio: a CVAT *skeleton* is one object with its named points, each
with ``outside`` and ``occluded`` flags (our visibility 0 / 1 / 2 exactly), and ``group_id``
ties a skeleton to its box and its masks; its mask RLE is plain run lengths. Label Studio's
keypoints are loose points that belong to no object (grouping two graspers' jaws needs
relations drawn by hand) and its brush masks are a bit-packed RLE of an RGBA image that only
its own converter reads. Label Studio users can export COCO, which ``coco_io`` reads.

An object is the shapes of one ``group_id`` in an image, or one ungrouped shape:
- a grasper: one ``<skeleton label="grasper">`` whose ``<points>`` are the skeleton's
  keypoints by name (``skeleton.KEYPOINTS``, each once); a ``<box>`` (else the head box from
  the keypoints and mask, as the dataset draws it) and ``<mask>`` / ``<polygon>`` shapes (their
  union is its mask);
- a bean: a ``<points label="bean">`` (its centre), a ``<box>`` and masks; a box or a mask is
  needed, the centre defaults to the mask's centroid or the box's centre;
- ``marker`` masks and polygons, grouped or not, make the image's marker mask.
A mask's ``rle`` runs over its box (left, top, width, height) row by row, starting with
background, as CVAT writes it.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np

from appliance.lab.dataset import head_box
from appliance.lab.labels_io import (DatasetError, Label, LabelledImage, check, check_image_file, export_images,
                                     unique_names)
from appliance.skeleton import BEAN, CLASSES, GRASPER, KEYPOINTS, MARKER

SHAPES = ("box", "skeleton", "points", "mask", "polygon")


def mask_to_rle(mask: np.ndarray) -> tuple[list[int], int, int, int, int]:
    """(H, W) bool -> (runs, left, top, width, height) over the mask's tight box."""
    ys, xs = np.nonzero(mask)
    left, top, right, bottom = int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())
    flat = mask[top:bottom + 1, left:right + 1].ravel()
    edges = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist()
    if flat[0]:
        runs = [0] + runs
    return runs, left, top, right - left + 1, bottom - top + 1


def rle_to_mask(runs: list[int], left: int, top: int, width: int, height: int, W: int, H: int) -> np.ndarray:
    """CVAT's mask runs over its box -> (H, W) bool; ValueError if they do not fit."""
    if sum(runs) != width * height or any(r < 0 for r in runs):
        raise ValueError(f"its runs cover {sum(runs)} pixels, not its {width} x {height} box")
    if left < 0 or top < 0 or left + width > W or top + height > H:
        raise ValueError(f"its box ({left}, {top}, {width} x {height}) reaches outside the {W}x{H} image")
    values = np.zeros(len(runs), bool)
    values[1::2] = True
    out = np.zeros((H, W), bool)
    out[top:top + height, left:left + width] = np.repeat(values, runs).reshape(height, width)
    return out


def _points(text: str) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")] for p in text.strip().split(";") if p], float).reshape(-1, 2)


def _shape_mask(el: ET.Element, W: int, H: int, at: str) -> np.ndarray:
    try:
        if el.tag == "mask":
            runs = [int(v) for v in el.attrib["rle"].split(",")]
            return rle_to_mask(runs, *(int(float(el.attrib[k])) for k in ("left", "top", "width", "height")), W, H)
        pts = _points(el.attrib["points"])
    except (KeyError, ValueError) as exc:
        raise DatasetError(f"{at}: {el.tag} is corrupt ({exc})") from None
    if len(pts) < 3:
        raise DatasetError(f"{at}: a polygon needs 3 or more points, got {len(pts)}")
    bad = (pts[:, 0] < -0.5) | (pts[:, 0] > W + 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > H + 0.5)
    if bad.any():
        x, y = pts[np.argmax(bad)]
        raise DatasetError(f"{at}: polygon point ({x:.1f}, {y:.1f}) is outside the {W}x{H} image")
    m = np.zeros((H, W), np.uint8)
    cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    return m > 0


def read_cvat(path: Path, images: Path | None = None) -> list[LabelledImage]:
    """A CVAT for images 1.1 file's images and objects, checked. ``images``: the folder image
    names are relative to (default ``images/`` beside the file if there is one, else its folder)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise DatasetError(f"{path}: not a readable XML file ({exc})") from None
    if root.tag != "annotations":
        raise DatasetError(f"{path}: not a CVAT for images file (its root is <{root.tag}>, not <annotations>)")
    base = Path(images) if images else (path.parent / "images" if (path.parent / "images").is_dir() else path.parent)
    items = []
    for im in root.iter("image"):
        name = Path(im.get("name", "")).name
        try:
            W, H = int(im.get("width")), int(im.get("height"))
        except (TypeError, ValueError):
            raise DatasetError(f"{path}: image {name!r} has no width and height") from None
        where = f"{path}: image {name!r}"
        groups: dict[str, list[tuple[int, ET.Element]]] = {}
        marker = None
        for n, el in enumerate((e for e in im if e.tag in SHAPES), start=1):
            label = el.get("label", "")
            if label not in (*CLASSES, MARKER):
                raise DatasetError(f"{where}, {el.tag} {n}: label {label!r} is not one of "
                                   f"{', '.join(CLASSES)} or {MARKER}")
            if label == MARKER:
                if el.tag not in ("mask", "polygon"):
                    raise DatasetError(f"{where}, {el.tag} {n} (marker): the marker is a mask or polygon")
                m = _shape_mask(el, W, H, f"{where}, {el.tag} {n} (marker)")
                marker = m if marker is None else marker | m
                continue
            g = el.get("group_id", "0")
            groups.setdefault(f"group {g}" if g != "0" else f"{el.tag} {n}", []).append((n, el))
        labels = [_object(name, shapes, W, H, where) for name, shapes in groups.items()]
        items.append(check(LabelledImage(name, base / im.get("name", ""), W, H, tuple(labels), marker,
                                         str(path))))
    unique_names(items)
    for it in items:
        check_image_file(it)
    return items


def _object(name: str, shapes: list[tuple[int, ET.Element]], W: int, H: int, where: str) -> Label:
    """One object from the shapes of its group."""
    classes = {el.get("label") for _, el in shapes}
    if len(classes) > 1:
        raise DatasetError(f"{where}, {name}: shapes of {' and '.join(sorted(classes))} in one group; "
                           "one group is one object")
    cls = CLASSES.index(classes.pop())
    at = f"{where}, {name} ({CLASSES[cls]})"
    by_tag: dict[str, list[ET.Element]] = {}
    for _, el in shapes:
        by_tag.setdefault(el.tag, []).append(el)
    for tag in ("box", "skeleton", "points"):
        if len(by_tag.get(tag, [])) > 1:
            raise DatasetError(f"{at}: {len(by_tag[tag])} {tag} shapes; an object has at most one")
    mask = None
    for el in by_tag.get("mask", []) + by_tag.get("polygon", []):
        m = _shape_mask(el, W, H, at)
        mask = m if mask is None else mask | m
    box = None
    if "box" in by_tag:
        b = by_tag["box"][0]
        try:
            box = np.array([float(b.attrib[k]) for k in ("xtl", "ytl", "xbr", "ybr")])
        except (KeyError, ValueError):
            raise DatasetError(f"{at}: box needs xtl, ytl, xbr, ybr") from None
    if cls == GRASPER:
        if "skeleton" not in by_tag:
            raise DatasetError(f"{at}: no skeleton; a grasper is labelled by its {len(KEYPOINTS)} keypoints "
                               f"({', '.join(KEYPOINTS)})")
        kp = _skeleton(by_tag["skeleton"][0], at)
        if box is None:
            box = head_box(mask if mask is not None else np.ones((H, W), bool), kp, min_px=0)
            if box is None:
                raise DatasetError(f"{at}: neither jaw nor wrist is in the image; draw its box, or "
                                   "leave the grasper out")
        return Label(cls, box, kp, mask, name)
    centre, vis = None, 2
    if "points" in by_tag:
        p = by_tag["points"][0]
        try:
            pts = _points(p.attrib["points"])
        except (KeyError, ValueError):
            raise DatasetError(f"{at}: its points are corrupt") from None
        if len(pts) != 1:
            raise DatasetError(f"{at}: a bean's points shape is its centre, one point, got {len(pts)}")
        centre, vis = pts[0], 1 if p.get("occluded") == "1" else 2
    if box is None and mask is not None:
        ys, xs = np.nonzero(mask)
        box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
    if box is None:
        raise DatasetError(f"{at}: no box or mask; draw the bean's box or mask")
    if centre is None:
        centre = np.argwhere(mask)[:, ::-1].mean(axis=0) if mask is not None else (box[:2] + box[2:]) / 2
    return Label(cls, box, np.tile([centre[0], centre[1], vis], (len(KEYPOINTS), 1)), mask, name)


def _skeleton(sk: ET.Element, at: str) -> np.ndarray:
    """(K, 3) x y v from a skeleton's named points."""
    found = {}
    for p in sk:
        if p.tag != "points":
            continue
        name = p.get("label", "")
        if name not in KEYPOINTS or name in found:
            raise DatasetError(f"{at}: skeleton point {name!r} is {'twice' if name in found else 'not one of'} "
                               f"the skeleton's {', '.join(KEYPOINTS)}")
        if p.get("outside") == "1":
            found[name] = (0.0, 0.0, 0)
            continue
        try:
            (x, y), = _points(p.attrib["points"])
        except (KeyError, ValueError):
            raise DatasetError(f"{at}: skeleton point {name!r} is corrupt") from None
        found[name] = (x, y, 1 if p.get("occluded") == "1" else 2)
    if len(found) != len(KEYPOINTS):
        missing = [k for k in KEYPOINTS if k not in found]
        raise DatasetError(f"{at}: skeleton has {len(found)} of the {len(KEYPOINTS)} keypoints; missing "
                           f"{', '.join(missing)}")
    return np.array([found[k] for k in KEYPOINTS], float)


# ------------------------------------------------------------------------ writing

def _f(v: float) -> str:
    return f"{float(v):.4f}".rstrip("0").rstrip(".")


def cvat_document(items: list[LabelledImage], file_names: list[str] | None = None) -> ET.ElementTree:
    """A CVAT for images 1.1 document of ``items`` (one group per object)."""
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    labels = ET.SubElement(ET.SubElement(ET.SubElement(root, "meta"), "task"), "labels")
    for name, kind in ((CLASSES[GRASPER], "skeleton"), (CLASSES[BEAN], "any"), (MARKER, "mask")):
        lab = ET.SubElement(labels, "label")
        ET.SubElement(lab, "name").text = name
        ET.SubElement(lab, "type").text = kind
    for k in KEYPOINTS:
        lab = ET.SubElement(labels, "label")
        ET.SubElement(lab, "name").text = k
        ET.SubElement(lab, "type").text = "points"
        ET.SubElement(lab, "parent").text = CLASSES[GRASPER]
    for i, it in enumerate(items):
        im = ET.SubElement(root, "image", id=str(i), name=file_names[i] if file_names else it.name,
                           width=str(it.width), height=str(it.height))
        for g, lab in enumerate(it.labels, start=1):
            cls = CLASSES[lab.cls]
            common = {"label": cls, "source": "manual", "group_id": str(g)}
            x0, y0, x1, y1 = lab.box
            ET.SubElement(im, "box", **common, occluded="0", xtl=_f(x0), ytl=_f(y0), xbr=_f(x1), ybr=_f(y1),
                          z_order="0")
            kp = np.asarray(lab.keypoints, float)
            if lab.cls == GRASPER:
                sk = ET.SubElement(im, "skeleton", **common, z_order="0")
                for k, (x, y, v) in zip(KEYPOINTS, kp):
                    ET.SubElement(sk, "points", label=k, source="manual", outside=str(int(v == 0)),
                                  occluded=str(int(v == 1)), points=f"{_f(x)},{_f(y)}")
            elif kp[0, 2] > 0:
                ET.SubElement(im, "points", **common, occluded=str(int(kp[0, 2] == 1)),
                              points=f"{_f(kp[0, 0])},{_f(kp[0, 1])}", z_order="0")
            if lab.mask is not None:
                _mask_element(im, lab.mask, common)
        if it.marker is not None and it.marker.any():
            _mask_element(im, it.marker, {"label": MARKER, "source": "manual"})
    ET.indent(root)
    return ET.ElementTree(root)


def _mask_element(parent: ET.Element, mask: np.ndarray, attrs: dict) -> None:
    runs, left, top, width, height = mask_to_rle(mask)
    ET.SubElement(parent, "mask", **attrs, occluded="0", rle=", ".join(map(str, runs)), left=str(left),
                  top=str(top), width=str(width), height=str(height), z_order="0")


def export_cvat(items: list[LabelledImage], out: Path) -> Path:
    """``out``/annotations.xml and the images in ``out``/images/ (CVAT's own export layout)."""
    out = export_images(items, out)
    path = out / "annotations.xml"
    cvat_document(items).write(path, encoding="utf-8", xml_declaration=True)
    return path
