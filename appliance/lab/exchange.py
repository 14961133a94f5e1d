"""``appliance dataset import`` and ``export``: labelling tools' formats to and from our layout.

Formats: ``coco`` (COCO keypoints JSON, coco_io), ``cvat`` (CVAT for images 1.1 XML, cvat_io),
``yolo`` (Ultralytics pose folders, labels_io). Import validates everything before it writes
anything, then substitutes (lab/substitute.py): a training split gets ``copies`` substituted
copies of each masked image, a validation split ``val`` is written as S1 with S2-S4 made from
it, as ``dataset synth`` lays out its own.
"""
from __future__ import annotations

import json
from pathlib import Path

from appliance.lab.coco_io import export_coco, read_coco
from appliance.lab.cvat_io import export_cvat, read_cvat
from appliance.lab.labels_io import DatasetError, LabelledImage, export_yolo, read_split, read_yolo, write_split
from appliance.lab.substitute import augment, variants

FORMATS = ("coco", "cvat", "yolo")


def read_any(fmt: str, src: Path, images: Path | None = None) -> list[LabelledImage]:
    """Every labelled image of ``src`` in format ``fmt``, checked."""
    src = Path(src)
    if not src.exists():
        raise DatasetError(f"{src}: no such file or folder")
    if fmt == "coco":
        return read_coco(src if src.is_file() else src / "annotations.json", images)
    if fmt == "cvat":
        return read_cvat(src if src.is_file() else src / "annotations.xml", images)
    if fmt == "yolo":
        return [it for items in read_yolo(src).values() for it in items]
    raise DatasetError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")


def import_dataset(fmt: str, src: Path, out: Path, split: str = "train", images: Path | None = None,
                   copies: int = 1, seed: int = 0, overwrite: bool = False) -> dict:
    """Import ``src`` into ``out``'s ``split`` (``val``: S1 to S4), substituted as module docstring."""
    items = read_any(fmt, src, images)
    target = "S1" if split == "val" else split
    counts = {"split": target, **write_split(items, out, target, overwrite=overwrite)}
    if split == "val":
        counts["variants"] = variants(out, "S1", seed=seed + 10_000)
    elif copies > 0:
        counts["substituted"] = augment(out, target, copies=copies, seed=seed)
    _note(out, {"format": fmt, "source": str(Path(src).resolve()), "split": target,
                "images": counts["images"], "copies": copies if split != "val" else 0})
    return counts


def _note(out: Path, entry: dict) -> None:
    """Append what was imported to dataset.json (which dataset synth writes too)."""
    path = Path(out) / "dataset.json"
    try:
        doc = json.loads(path.read_text()) if path.exists() else {}
    except json.JSONDecodeError:
        doc = {}
    doc.setdefault("imported", []).append(entry)
    path.write_text(json.dumps(doc, indent=2))


def export_dataset(data: Path, split: str, fmt: str, out: Path) -> dict:
    """Write split ``split`` of our layout in ``data`` as ``fmt`` into folder ``out``."""
    items = read_split(data, split)
    if fmt == "coco":
        path = export_coco(items, out)
    elif fmt == "cvat":
        path = export_cvat(items, out)
    elif fmt == "yolo":
        export_yolo(items, out, split)
        path = Path(out)
    else:
        raise DatasetError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
    return {"images": len(items), "objects": sum(len(it.labels) for it in items),
            "masked": sum(it.has_masks for it in items), "written": str(path)}
