"""Pre-labels from the other views (multi-view bootstrapping) for the views mining flagged.

For a flagged view v of a frame set the reconstruction runs again without v's detections; every
tool and bean it finds is projected into v, as the label for a person to correct: a grasper's
four keypoints (visible where they land in the image; jaw A the tip left of the shaft axis, as
the dataset names them; the shaft point ``detector.shaft_point_mm`` up the reconstructed shaft) with the head box the dataset draws around them, a bean's centre with
its projected size as box. ``views`` says how many views agree with each: for a tool, the views
whose wrist and jaw tips all lie within ``AGREE_PX`` of its 3D; for a bean, the views it was
triangulated from.

``write`` puts the flagged images with their pre-labels into a folder a labelling tool opens
and ``appliance dataset import`` reads back: ``images/``, ``annotations.json`` (COCO; each
annotation's ``easyvis`` field says how many views placed it and why the view was flagged) and
``annotations.xml`` (CVAT for images).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from appliance.lab.coco_io import coco_document
from appliance.lab.cvat_io import cvat_document
from appliance.lab.dataset import head_box, order_jaws
from appliance.lab.labels_io import Label, LabelledImage
from appliance.lab.mine import Miner, MinedSet, head_error
from appliance.render.meshes import BEAN_SIZE_MM
from appliance.skeleton import BEAN, GRASPER, KEYPOINTS, SHAFT, WRIST

JPEG_QUALITY = 95
AGREE_PX = 5.0      # a view agrees with a tool's 3D if its wrist and jaw tips are all this near it


@dataclass(frozen=True)
class PreLabel:
    """A label projected into a view, and how many views placed it."""

    label: Label
    views: int


def _agreeing(miner: Miner, tool, agree_px: float) -> int:
    """How many views' wrist and jaw tips all lie within ``agree_px`` of the tool's 3D."""
    proj = miner.rig.project(tool.keypoints_mm)
    n = 0
    for u in range(len(miner.rig)):
        e = head_error(proj[u], tool.uv[u])
        n += bool(np.isfinite(e).any() and np.nanmax(e) <= agree_px)
    return n


def prelabels(miner: Miner, m: MinedSet, v: int, agree_px: float = AGREE_PX) -> list[PreLabel]:
    """Every object the other views reconstruct, projected into view ``v`` of frame set ``m``."""
    dets = [d if u != v else [] for u, d in enumerate(m.detections)]
    rec = miner.reconstruct(dets, m.priors)
    cam = miner.rig[v]
    W, H = cam.size
    out = []
    shaft_mm = miner.cfg.detector.shaft_point_mm
    for t, tool in enumerate(rec.tools):
        X = np.array(tool.keypoints_mm, float)
        if np.isfinite(tool.shaft_dir).all() and np.isfinite(X[WRIST]).all():
            # views place the shaft point anywhere along the shaft, so it is not triangulated: it is
            # where the labels put it, shaft_point_mm up the shaft from the wrist
            X[SHAFT] = X[WRIST] - shaft_mm * tool.shaft_dir
        uv = cam.project(X)                                                  # (4, 2)
        inside = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        kp = np.zeros((len(KEYPOINTS), 3))
        kp[inside, :2] = uv[inside]
        kp[inside, 2] = 2
        kp = order_jaws(kp)
        box = head_box(np.ones((H, W), bool), kp, min_px=0)
        if box is None:
            continue
        out.append(PreLabel(Label(GRASPER, box, kp, None, f"tool {t}"), _agreeing(miner, tool, agree_px)))
    r_mm = max(BEAN_SIZE_MM) / 2
    for b, bean in enumerate(rec.beans):
        c = cam.project(bean.position_mm[None])[0]
        depth = float((cam.R @ bean.position_mm + cam.t)[2])
        if not np.isfinite(c).all() or depth <= 0 or not (0 <= c[0] <= W - 1 and 0 <= c[1] <= H - 1):
            continue
        r = cam.K[0, 0] * r_mm / depth
        box = np.clip([c[0] - r, c[1] - r, c[0] + r, c[1] + r], 0, [W, H, W, H])
        out.append(PreLabel(Label(BEAN, box, np.tile([c[0], c[1], 2], (len(KEYPOINTS), 1)), None, f"bean {b}"),
                            int(bean.used.sum())))
    return out


def image_name(recording: Path, m: MinedSet, camera: str) -> str:
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in camera)
    return f"{Path(recording).name}_s{m.sync_index:06d}_{safe}.jpg"


def write(out: Path, recording: Path, miner: Miner, chosen: list[MinedSet], images: dict) -> dict:
    """The flagged views of ``chosen`` (images: (index, view) -> drivers Frame) with their pre-labels,
    as COCO and CVAT, into ``out``; returns what was written."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    items, extra = [], []
    for m in chosen:
        for v in m.views():
            frame = images.get((m.index, v))
            if frame is None or frame.image is None:
                continue
            img = frame.image
            name = image_name(recording, m, miner.rig.names[v])
            jpeg = getattr(frame, "jpeg", None)          # a session's own JPEG, as the camera sent it
            if jpeg is not None:
                (out / "images" / name).write_bytes(jpeg)
            else:
                cv2.imwrite(str(out / "images" / name), img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            pls = prelabels(miner, m, v)
            why = sorted({f.kind for f in m.flags if f.view == v})
            h, w = img.shape[:2]
            items.append(LabelledImage(name, out / "images" / name, w, h, tuple(p.label for p in pls),
                                       None, "pre-labels"))
            extra.append([{"easyvis": {"views": p.views, "flagged": why, "sync_index": m.sync_index,
                                       "camera": miner.rig.names[v]}} for p in pls])
    (out / "annotations.json").write_text(json.dumps(coco_document(items, extra=extra)))
    cvat_document(items).write(out / "annotations.xml", encoding="utf-8", xml_declaration=True)
    return {"images": len(items), "labels": sum(len(i.labels) for i in items),
            "agreed_3": sum(p["easyvis"]["views"] >= 3 for e in extra for p in e)}


def read_images(miner: Miner, recording: Path, wanted: set[tuple[int, int]]) -> dict:
    """The frames (index, view) -> drivers Frame of ``wanted``, read from the session again."""
    from appliance.lab.mine import replay_config
    from appliance.pipeline.build import build_source

    source, _ = build_source(replay_config(miner.cfg, recording), realtime=False)
    last = max((i for i, _ in wanted), default=-1)
    got = {}
    source.open()
    try:
        for index, fs in enumerate(source):
            if index > last:
                break
            for i, v in wanted:
                if i == index and fs.frames[v] is not None:
                    got[(i, v)] = fs.frames[v]
    finally:
        source.close()
    return got
