"""ST-Pose-style dataset from the simulator, in Ultralytics pose format.

Classes: 0 grasper, 1 bean. Keypoints (kpt_shape [4, 3]): jaw tip A, jaw tip B,
wrist, shaft point; ``flip_idx`` swaps the jaws. Beans carry their centre in all
four keypoint slots, so the model learns a precise bean centre (a box centre is
not one) and every class has the same keypoint layout.
Visibility: 2 visible, 1 in the image but occluded, 0 outside the image (x=y=0).
Boxes are the tight box of each instance's visible pixels (its mask).

Per image the object mask (0 background, 1 + t grasper t, 100 + b bean b) and
the marker mask are written as PNG, as in the paper's Fig. 5, and the paper's
augmentations are applied from them: background substitution with a random
texture and marker substitution with the rod's texture (inpainted from the shaft).
Validation variants: S1 none, S2 marker substituted, S3 background substituted,
S4 both.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import ApplianceError
from .rig import Rig
from .sim import Simulator, SimFrameSet, View
from .sim.motion import random_scene
from .sim.renderer import ID_BEAN0, ID_TOOL0
from .sim.rigs import look_at, sim_rig
from .sim.scene import GRASPER_FLIP_IDX, Look
from .sim.textures import N_FLOORS, random_background

CLASSES = ("grasper", "bean")
MIN_TOOL_PX, MIN_BEAN_PX = 60, 15
VARIANTS = {"S1": (False, False), "S2": (True, False), "S3": (False, True), "S4": (True, True)}


@dataclass(frozen=True)
class Instance:
    """One labelled object: cls, box (4,) x0 y0 x1 y1 px, keypoints (4, 3) x y v."""

    cls: int
    box: np.ndarray
    keypoints: np.ndarray


def instances(fs: SimFrameSet, v: int) -> list[Instance]:
    """Labels of view v of a rendered frame set."""
    view, truth = fs.views[v], fs.truth
    h, w = view.ids.shape
    out = []
    for t in range(truth.keypoints_3d.shape[0]):
        box = _mask_box(view.tool_mask(t), MIN_TOOL_PX)
        if box is None:
            continue
        kp = np.zeros((4, 3))
        vis = truth.visibility[v, t]
        kp[:, :2] = np.where(vis[:, None] > 0, truth.keypoints_2d[v, t], 0.0)
        kp[:, 2] = vis
        out.append(Instance(0, box, kp))
    for b in range(truth.beans_3d.shape[0]):
        box = _mask_box(view.bean_mask(b), MIN_BEAN_PX)
        if box is None:
            continue
        vis = truth.bean_visibility[v, b]
        c = truth.beans_2d[v, b] if vis > 0 else np.zeros(2)
        out.append(Instance(1, box, np.tile([c[0], c[1], vis], (4, 1))))
    return out


def _mask_box(mask: np.ndarray, min_px: int):
    ys, xs = np.nonzero(mask)
    if len(xs) < min_px:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=float)


def object_mask(view: View) -> np.ndarray:
    """(H, W) uint8: 0 background, 1 + t grasper t, 100 + b bean b."""
    ids = view.ids
    out = np.zeros(ids.shape, np.uint8)
    tool = (ids >= ID_TOOL0) & (ids < ID_BEAN0)
    out[tool] = 1 + (ids[tool] - ID_TOOL0) // 10
    bean = ids >= ID_BEAN0
    out[bean] = 100 + (ids[bean] - ID_BEAN0)
    return out


def substitute_marker(image: np.ndarray, marker: np.ndarray) -> np.ndarray:
    """Replace the marker band with the rod texture around it (inpainting from the shaft)."""
    if not marker.any():
        return image
    m = cv2.dilate(marker.astype(np.uint8) * 255, np.ones((3, 3), np.uint8))
    return cv2.inpaint(image, m, 3, cv2.INPAINT_TELEA)


def substitute_background(image: np.ndarray, objects: np.ndarray, rng) -> np.ndarray:
    """Replace everything but the tools and beans with a random texture."""
    bg = random_background(rng, *image.shape[:2])
    fg = cv2.dilate((objects > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return np.where(fg[..., None], image, bg)


def label_lines(insts: list[Instance], width: int, height: int) -> list[str]:
    lines = []
    for inst in insts:
        x0, y0, x1, y1 = inst.box
        vals = [(x0 + x1) / 2 / width, (y0 + y1) / 2 / height, (x1 - x0) / width, (y1 - y0) / height]
        for x, y, v in inst.keypoints:
            vals += [x / width, y / height, v]
        lines.append(f"{inst.cls} " + " ".join(f"{x:.6f}" for x in vals))
    return lines


def random_look(rng: np.random.Generator) -> Look:
    gray = rng.uniform(0.08, 0.35)
    jaw = rng.uniform(0.45, 0.8)
    return Look(floor_texture=int(rng.integers(N_FLOORS)),
                light_dir=tuple(rng.normal(0, 1, 3) * (1, 1, 0.5) + (0, 0, 1.0)),
                light_intensity=float(rng.uniform(0.6, 1.4)), ambient=float(rng.uniform(0.15, 0.45)),
                tool_color=tuple(np.clip(gray + rng.normal(0, 0.02, 3), 0, 1)),
                jaw_color=tuple(np.clip(jaw + rng.normal(0, 0.04, 3), 0, 1)),
                marker_color=tuple(rng.uniform(0, 1, 3) * (1, 1, 1)),
                wall_color=tuple(rng.uniform(0.05, 0.5, 3)),
                cup_color=tuple(rng.uniform(0.5, 1.0, 3)))


def jittered_rig(rng: np.random.Generator, width: int = 640, height: int = 480) -> Rig:
    """A trocar array moved and turned a little: viewpoint diversity for training."""
    base = sim_rig([rng.choice(["left", "right"])], width, height, float(rng.uniform(72, 88)))
    cams = []
    for c in base.cameras:
        eye = c.center + rng.normal(0, 12, 3)
        target = eye + c.R[2] * 120 + rng.normal(0, 18, 3)
        R, t = look_at(eye, target)
        roll = np.radians(rng.normal(0, 8))
        Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        cams.append(c.with_pose(Rz @ R, Rz @ t))
    return Rig(cams)


def synth(out: Path, images: int, seed: int = 0, val_images: int = 300,
          augment_p: tuple[float, float] = (0.7, 0.5), progress=print) -> dict:
    """Write the dataset: ``images`` training images (M4 augmentation) and S1-S4."""
    out = Path(out)
    if images < 1:
        raise ApplianceError("dataset synth: --images must be at least 1")
    out.mkdir(parents=True, exist_ok=True)
    counts = {}
    sim = None
    for split, n, split_seed in (("train", images, seed), ("val", val_images, seed + 10_000)):
        rng = np.random.default_rng(split_seed)
        names = ["train"] if split == "train" else list(VARIANTS)
        for name in names:
            for sub in ("images", "labels", "masks"):
                (out / sub / name).mkdir(parents=True, exist_ok=True)
        done, stats = 0, {"grasper": 0, "bean": 0}
        while done < n:
            rig = jittered_rig(rng)
            if sim is None:
                sim = Simulator(rig)
            sim.rig = rig
            fs = sim.render(random_scene(rng, marker=True), random_look(rng))
            for v in range(len(rig)):
                if done >= n:
                    break
                view = fs.views[v]
                insts = instances(fs, v)
                objects, marker = object_mask(view), view.marker_mask()
                stem = f"{split}_{done:06d}"
                lines = label_lines(insts, view.image.shape[1], view.image.shape[0])
                for inst in insts:
                    stats[CLASSES[inst.cls]] += 1
                if split == "train":
                    variants = {"train": (rng.random() < augment_p[0], rng.random() < augment_p[1])}
                else:
                    variants = VARIANTS
                for name, (sub_marker, sub_bg) in variants.items():
                    img = view.image
                    if sub_marker:
                        img = substitute_marker(img, marker)
                    if sub_bg:
                        img = substitute_background(img, objects, np.random.default_rng(done * 7 + split_seed))
                    cv2.imwrite(str(out / "images" / name / f"{stem}.jpg"), img,
                                [cv2.IMWRITE_JPEG_QUALITY, 93])
                    (out / "labels" / name / f"{stem}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
                cv2.imwrite(str(out / "masks" / names[0] / f"{stem}_object.png"), objects)
                cv2.imwrite(str(out / "masks" / names[0] / f"{stem}_marker.png"), marker.astype(np.uint8) * 255)
                done += 1
            if progress and done % 500 < len(rig):
                progress(f"dataset: {split} {done}/{n}")
        counts[split] = {"images": n, **stats}
    data = {"path": str(out.resolve()), "train": "images/train", "val": "images/S4",
            "kpt_shape": [4, 3], "flip_idx": list(GRASPER_FLIP_IDX),
            "names": list(CLASSES)}
    (out / "data.yaml").write_text(
        "# EasyVis ST-Pose-style synthetic dataset (appliance dataset synth)\n"
        "# keypoints: jaw_a, jaw_b, wrist, shaft; beans carry their centre in all four slots\n"
        + "\n".join(f"{k}: {json.dumps(v)}" for k, v in data.items()) + "\n")
    (out / "dataset.json").write_text(json.dumps({"seed": seed, "counts": counts,
                                                  "variants": {k: {"marker_substituted": m, "background_substituted": b}
                                                               for k, (m, b) in VARIANTS.items()},
                                                  "train_augment_p": {"marker": augment_p[0], "background": augment_p[1]}},
                                                 indent=2))
    return counts
