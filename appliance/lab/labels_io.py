"""Labelled images in and out of our dataset layout, checked on the way in.

A ``LabelledImage`` is one image file with its objects (``Label``: class, box, the skeleton's
keypoints, and the object's mask) and its marker mask. Every reader (``coco_io``, ``cvat_io``,
``read_yolo`` here) makes them; ``check`` validates one and names the file and the label in
each error; ``write_split`` puts them into our layout, which ``read_split`` reads back:

    images/<split>/<stem>.<ext>      the image, copied as it came
    labels/<split>/<stem>.txt        Ultralytics pose labels (dataset.label_lines)
    masks/<split>/<stem>_object.png  0 background, 1 + t the t-th grasper of the label file,
                                     100 + b the b-th bean (where masks overlap, the later wins)
    masks/<split>/<stem>_marker.png  255 on the marker band

Masks are all or nothing per image: background substitution paints over every pixel that is
no object's, so an image with some objects unmasked would lose them. An image without masks
is kept (it trains the model as it is) and is left out of substitution (lab/substitute.py).

On the way in a grasper's jaws are named as the dataset names them (jaw A the tip left of the
shaft axis, dataset.order_jaws) and a bean's centre fills all four keypoint slots.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from appliance.errors import ApplianceError
from appliance.lab.dataset import VARIANTS, Instance, label_lines, order_jaws
from appliance.skeleton import BEAN, CLASSES, FLIP_IDX, GRASPER, KEYPOINTS

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
EDGE_PX = 0.5           # a box or keypoint this far past the image's edge is the tool's rounding
BEAN_ID0 = 100          # object mask ids: 1 + t grasper t, BEAN_ID0 + b bean b


class DatasetError(ApplianceError):
    """A label file, or the image it labels, is invalid: the message names the file, the image
    and the label."""


@dataclass(frozen=True)
class Label:
    """One object of an image. box (4,) x0 y0 x1 y1 px; keypoints (K, 3) x y v in the skeleton's
    order (v 2 visible, 1 occluded, 0 outside the image, x = y = 0); mask (H, W) bool or None;
    name: how its file calls it ("annotation 12", "line 3"), for messages."""

    cls: int
    box: np.ndarray
    keypoints: np.ndarray
    mask: np.ndarray | None = None
    name: str = ""


@dataclass(frozen=True)
class LabelledImage:
    """An image file and its labels. name: its file name in the dataset (unique in a split);
    path: where the file is; source: the label file it came from (for messages);
    marker: (H, W) bool or None."""

    name: str
    path: Path
    width: int
    height: int
    labels: tuple[Label, ...]
    marker: np.ndarray | None = None
    source: str = ""

    @property
    def has_masks(self) -> bool:
        return bool(self.labels) and all(lab.mask is not None for lab in self.labels)

    def object_mask(self) -> np.ndarray:
        """(H, W) uint8 in the layout's ids (module docstring)."""
        out = np.zeros((self.height, self.width), np.uint8)
        counts = {GRASPER: 0, BEAN: 0}
        for lab in self.labels:
            rank = counts[lab.cls]
            counts[lab.cls] += 1
            if lab.mask is not None:
                out[lab.mask] = 1 + rank if lab.cls == GRASPER else BEAN_ID0 + rank
        return out


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:.1f}" for v in values) + "]"


def check(item: LabelledImage) -> LabelledImage:
    """``item`` validated, boxes clipped to the image, jaws ordered and bean centres filled in;
    DatasetError naming the file, the image and the label otherwise."""
    W, H = item.width, item.height
    where = f"{item.source}: image {item.name!r}"
    if W < 1 or H < 1:
        raise DatasetError(f"{where}: size {W}x{H}; give the image's width and height in px")
    labels = []
    for lab in item.labels:
        if not 0 <= lab.cls < len(CLASSES):
            raise DatasetError(f"{where}, {lab.name}: class {lab.cls} is not one of "
                               + ", ".join(f"{i} {c}" for i, c in enumerate(CLASSES)))
        at = f"{where}, {lab.name} ({CLASSES[lab.cls]})"
        kp = np.array(lab.keypoints, float).reshape(-1, 3) if np.size(lab.keypoints) % 3 == 0 else None
        if kp is None or kp.shape[0] != len(KEYPOINTS):
            n = np.size(lab.keypoints) / 3
            raise DatasetError(f"{at}: {n:g} keypoints; the skeleton has {len(KEYPOINTS)}: "
                               f"{', '.join(KEYPOINTS)}")
        box = np.asarray(lab.box, float).reshape(4)
        if not np.isfinite(box).all() or box[2] <= box[0] or box[3] <= box[1]:
            raise DatasetError(f"{at}: box {_fmt(box)} (x0, y0, x1, y1) is empty")
        if box[0] < -EDGE_PX or box[1] < -EDGE_PX or box[2] > W + EDGE_PX or box[3] > H + EDGE_PX:
            raise DatasetError(f"{at}: box {_fmt(box)} (x0, y0, x1, y1) reaches outside the {W}x{H} image")
        for k, (x, y, v) in enumerate(kp):
            if v not in (0, 1, 2):
                raise DatasetError(f"{at}: keypoint {KEYPOINTS[k]} has visibility {v:g}; use 0 (outside "
                                   f"the image), 1 (occluded) or 2 (visible)")
            if v > 0 and not (-EDGE_PX <= x <= W + EDGE_PX and -EDGE_PX <= y <= H + EDGE_PX):
                raise DatasetError(f"{at}: keypoint {KEYPOINTS[k]} at ({x:.1f}, {y:.1f}) is outside the "
                                   f"{W}x{H} image; mark it outside (visibility 0)")
        kp[kp[:, 2] == 0, :2] = 0.0
        kp[:, 0] = np.where(kp[:, 2] > 0, np.clip(kp[:, 0], 0, W), 0.0)
        kp[:, 1] = np.where(kp[:, 2] > 0, np.clip(kp[:, 1], 0, H), 0.0)
        if lab.cls == BEAN:
            kp = _bean_keypoints(kp)
        else:
            kp = order_jaws(kp)
        mask = lab.mask
        if mask is not None:
            mask = np.asarray(mask, bool)
            if mask.shape != (H, W):
                raise DatasetError(f"{at}: mask is {mask.shape[1]}x{mask.shape[0]}, the image is {W}x{H}")
            if not mask.any():
                raise DatasetError(f"{at}: mask is empty; draw the object's pixels or leave the mask out")
        labels.append(replace(lab, box=np.clip(box, 0, (W, H, W, H)), keypoints=kp, mask=mask))
    masked = sum(lab.mask is not None for lab in labels)
    if 0 < masked < len(labels):
        raise DatasetError(f"{where}: {masked} of {len(labels)} objects have a mask; give every object "
                           "a mask or none (background substitution paints over what no mask holds)")
    marker = item.marker
    if marker is not None:
        marker = np.asarray(marker, bool)
        if marker.shape != (H, W):
            raise DatasetError(f"{where}: marker mask is {marker.shape[1]}x{marker.shape[0]}, "
                               f"the image is {W}x{H}")
    return replace(item, labels=tuple(labels), marker=marker)


def _bean_keypoints(kp: np.ndarray) -> np.ndarray:
    """A bean's (K, 3): the mean of its labelled slots in every slot, the best visibility."""
    seen = kp[:, 2] > 0
    if not seen.any():
        return np.zeros_like(kp)
    c = kp[seen, :2].mean(axis=0)
    return np.tile([c[0], c[1], kp[:, 2].max()], (kp.shape[0], 1))


def check_image_file(item: LabelledImage) -> None:
    """DatasetError unless the image file is there, readable and of the labelled size."""
    where = f"{item.source}: image {item.name!r}"
    if not item.path.is_file():
        raise DatasetError(f"{where}: no such file {item.path}")
    img = cv2.imread(str(item.path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{where}: {item.path} is not an image OpenCV can read")
    h, w = img.shape[:2]
    if (w, h) != (item.width, item.height):
        raise DatasetError(f"{where}: the file is {w}x{h}, the labels say {item.width}x{item.height}")


def unique_names(items: list[LabelledImage]) -> None:
    """DatasetError if two images would get one file name in the dataset."""
    seen: dict[str, LabelledImage] = {}
    for it in items:
        if it.name in seen:
            raise DatasetError(f"{it.source}: images {seen[it.name].path} and {it.path} would both be "
                               f"{it.name!r} in the dataset; rename one")
        seen[it.name] = it


# ------------------------------------------------------------------------ our layout

def mask_split(data: Path, split: str) -> Path:
    """Where a split's masks are: its own folder, or S1's for the other validation variants
    (dataset.synth stores the val masks once)."""
    own = Path(data) / "masks" / split
    if split in VARIANTS and not own.is_dir():
        return Path(data) / "masks" / "S1"
    return own


def write_split(items: list[LabelledImage], data: Path, split: str = "train",
                overwrite: bool = False) -> dict:
    """Write checked images into ``data``'s layout; a data.yaml if there is none."""
    data = Path(data)
    unique_names(items)
    dirs = {sub: data / sub / split for sub in ("images", "labels", "masks")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    counts = {"images": 0, "grasper": 0, "bean": 0, "masked": 0, "marker": 0}
    for it in items:
        stem = Path(it.name).stem
        dst = dirs["images"] / it.name
        if not overwrite and (dst.exists() or any(dirs["images"].glob(f"{stem}.*"))):
            raise DatasetError(f"{data}: {it.name} is already in split {split!r}; import into another "
                               "folder or split, or pass --overwrite")
        copy_image(it, dst)
        insts = [Instance(lab.cls, lab.box, lab.keypoints) for lab in it.labels]
        lines = label_lines(insts, it.width, it.height)
        (dirs["labels"] / f"{stem}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
        for suffix, mask in (("object", it.object_mask() if it.has_masks else None),
                             ("marker", None if it.marker is None else it.marker.astype(np.uint8) * 255)):
            path = dirs["masks"] / f"{stem}_{suffix}.png"
            if mask is not None:
                cv2.imwrite(str(path), mask)
            elif path.exists():
                path.unlink()
        counts["images"] += 1
        counts["masked"] += it.has_masks
        counts["marker"] += it.marker is not None
        for lab in it.labels:
            counts[CLASSES[lab.cls]] += 1
    write_data_yaml(data, val=split if split in VARIANTS or split == "val" else None)
    return counts


def write_data_yaml(data: Path, val: str | None = None) -> Path:
    """data.yaml for Ultralytics, unless there is one: train on images/train, validate on ``val``
    (default S4 if there is one, else train)."""
    path = Path(data) / "data.yaml"
    if path.exists():
        return path
    if val is None:
        val = "S4" if (Path(data) / "images" / "S4").is_dir() else "train"
    fields = {"path": str(Path(data).resolve()), "train": "images/train", "val": f"images/{val}",
              "kpt_shape": [len(KEYPOINTS), 3], "flip_idx": list(FLIP_IDX), "names": list(CLASSES)}
    path.write_text("# EasyVis dataset (appliance dataset import)\n"
                    f"# keypoints: {', '.join(KEYPOINTS)}; beans carry their centre in all four slots\n"
                    + "\n".join(f"{k}: {json.dumps(v)}" for k, v in fields.items()) + "\n")
    return path


def read_split(data: Path, split: str, source: str | None = None) -> list[LabelledImage]:
    """A split of our layout (or any Ultralytics pose folder) as LabelledImages, checked. Masks
    are matched to labels by their ids' rank (as write_split numbers them) and by overlap, so
    datasets whose ids follow the simulator's numbering read too."""
    data = Path(data)
    img_dir = data / "images" / split
    if not img_dir.is_dir():
        raise DatasetError(f"{data}: no split {split!r} (no folder {img_dir}); the splits here: "
                           + (", ".join(sorted(p.name for p in (data / 'images').iterdir() if p.is_dir()))
                              if (data / "images").is_dir() else "none"))
    masks = mask_split(data, split)
    items = []
    for img_path in sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        img = cv2.imread(str(img_path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(f"{img_path}: not an image OpenCV can read")
        h, w = img.shape[:2]
        lab_path = data / "labels" / split / f"{img_path.stem}.txt"
        labels = read_label_file(lab_path, w, h)
        objects = _read_png(masks / f"{img_path.stem}_object.png")
        marker = _read_png(masks / f"{img_path.stem}_marker.png")
        if objects is not None and labels:
            labels = [replace(lab, mask=m) for lab, m in zip(labels, split_objects(objects, labels))]
        item = LabelledImage(img_path.name, img_path, w, h, tuple(labels),
                             None if marker is None else marker > 0, source or str(lab_path))
        items.append(check(item))
    return items


def _read_png(path: Path) -> np.ndarray | None:
    if not path.exists():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise DatasetError(f"{path}: not a PNG OpenCV can read")
    return m


def read_label_file(path: Path, width: int, height: int) -> list[Label]:
    """An Ultralytics pose label file (cls cx cy w h, then K x y v; normalised) in px of a
    width x height image; no file: no labels."""
    if not path.exists():
        return []
    K = len(KEYPOINTS)
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}: line {n}"
        try:
            vals = np.array(line.split(), float)
        except ValueError:
            raise DatasetError(f"{where}: not numbers: {line.strip()[:60]!r}") from None
        if vals.size != 5 + 3 * K:
            raise DatasetError(f"{where}: {vals.size} columns, expected {5 + 3 * K} (class, box cx cy w h, "
                               f"{K} keypoints x y v: {', '.join(KEYPOINTS)})")
        cls = int(vals[0])
        if cls != vals[0] or not 0 <= cls < len(CLASSES):
            raise DatasetError(f"{where}: class {vals[0]:g} is not one of "
                               + ", ".join(f"{i} {c}" for i, c in enumerate(CLASSES)))
        cx, cy, bw, bh = vals[1:5] * (width, height, width, height)
        kp = vals[5:].reshape(K, 3) * (width, height, 1)
        out.append(Label(cls, np.array([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2]), kp,
                         name=f"line {n}"))
    return out


def split_objects(objects: np.ndarray, labels: list[Label]) -> list[np.ndarray | None]:
    """Each label's mask (H, W) bool from an object mask, or None where no id fits it."""
    out: list[np.ndarray | None] = [None] * len(labels)
    ids = [int(i) for i in np.unique(objects) if i > 0]
    for cls, pool, id0 in ((GRASPER, [i for i in ids if i < BEAN_ID0], 1),
                           (BEAN, [i for i in ids if i >= BEAN_ID0], BEAN_ID0)):
        mine = [n for n, lab in enumerate(labels) if lab.cls == cls]
        boxes = {}
        for i in pool:
            ys, xs = np.nonzero(objects == i)
            boxes[i] = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
        scores = []
        for rank, n in enumerate(mine):
            for i in pool:
                s = _iou(labels[n].box, boxes[i]) + 0.1 * _hits(objects == i, labels[n].keypoints)
                if s > 0:
                    scores.append((s + (1.0 if i == id0 + rank else 0.0), n, i))
        taken_n, taken_i = set(), set()
        for _, n, i in sorted(scores, reverse=True):
            if n not in taken_n and i not in taken_i:
                out[n] = objects == i
                taken_n.add(n)
                taken_i.add(i)
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(iw, 0) * max(ih, 0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _hits(mask: np.ndarray, kp: np.ndarray) -> int:
    """How many labelled keypoints (K, 3) lie on the mask, within 2 px."""
    h, w = mask.shape
    n = 0
    for x, y, v in kp:
        if v > 0:
            xi, yi = int(round(x)), int(round(y))
            n += bool(mask[max(0, yi - 2): yi + 3, max(0, xi - 2): xi + 3].any())
    return n


# ------------------------------------------------------------------------ Ultralytics pose folders

def read_yolo(src: Path, splits: list[str] | None = None) -> dict[str, list[LabelledImage]]:
    """An Ultralytics pose dataset folder (data.yaml, images/<split>/, labels/<split>/; masks/ as
    our layout adds them), checked: its kpt_shape and names must be the appliance's."""
    src = Path(src)
    yaml_path = src / "data.yaml"
    if yaml_path.exists():
        meta = read_data_yaml(yaml_path)
        K = len(KEYPOINTS)
        if "kpt_shape" in meta and meta["kpt_shape"] != [K, 3]:
            raise DatasetError(f"{yaml_path}: kpt_shape {meta['kpt_shape']}, the skeleton needs [{K}, 3] "
                               f"({', '.join(KEYPOINTS)} with x, y, visibility)")
        names = meta.get("names")
        if isinstance(names, dict):
            names = [names[k] for k in sorted(names, key=int)]
        if names is not None and list(names) != list(CLASSES):
            raise DatasetError(f"{yaml_path}: names {list(names)}, the appliance's classes are "
                               + ", ".join(f"{i} {c}" for i, c in enumerate(CLASSES)))
    if splits is None:
        if not (src / "images").is_dir():
            raise DatasetError(f"{src}: no images/ folder; an Ultralytics pose dataset has "
                               "images/<split>/ and labels/<split>/")
        splits = sorted(p.name for p in (src / "images").iterdir() if p.is_dir())
    return {s: read_split(src, s) for s in splits}


def read_data_yaml(path: Path) -> dict:
    """The top-level ``key: value`` lines of a data.yaml, values as JSON where they parse (our
    data.yaml files write them so; flow lists and plain strings of others read too)."""
    out: dict = {}
    names_block = None
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        if names_block is not None and line.startswith((" ", "\t")) and ":" in line:
            k, v = line.split(":", 1)
            names_block[k.strip()] = v.strip().strip("'\"")
            continue
        names_block = None
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        key, value = key.strip(), value.split(" #")[0].strip()
        if not value:
            out[key] = names_block = {}
            continue
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            inner = value.strip("[]")
            out[key] = [s.strip().strip("'\"") for s in inner.split(",")] if value.startswith("[") else value
    return out


def export_yolo(items: list[LabelledImage], out: Path, split: str) -> dict:
    """Our layout is an Ultralytics pose folder: the images, labels and masks of ``split``."""
    return write_split(items, out, split, overwrite=True)


def copy_image(item: LabelledImage, dst: Path) -> None:
    """``item``'s image file to ``dst``, unless it is that file already."""
    if Path(dst).resolve() != Path(item.path).resolve():
        shutil.copyfile(item.path, dst)


def export_images(items: list[LabelledImage], out: Path) -> Path:
    """The images of ``items`` into ``out``/images/ (the layout COCO and CVAT exports share); ``out``."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for it in items:
        copy_image(it, out / "images" / it.name)
    return out
