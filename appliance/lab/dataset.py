"""ST-Pose-style dataset from the simulator, in Ultralytics pose format.

Classes: 0 grasper, 1 bean. Keypoints (kpt_shape [4, 3]): jaw tip A, jaw tip B,
wrist, shaft point; ``flip_idx`` swaps the jaws. Beans carry their centre in all
four keypoint slots, so the model learns a precise bean centre (a box centre is
not one) and every class has the same keypoint layout.
Visibility: 2 visible, 1 in the image but occluded, 0 outside the image (x=y=0).
The two jaw tips look alike, so which one is "A" must be decidable from the image
or a model learns their average (measured: both predicted on one spot between
them): in every label jaw A is the tip on the left of the shaft axis as the image
shows it (wrist minus shaft point; cross product > 0 in image coordinates), jaw B
the other. A horizontal flip swaps the sides, which ``flip_idx`` does too.
A bean's box is the tight box of its visible pixels (its mask). A grasper's box
covers its functional head, as under a laparoscope: the in-image keypoints
(jaws, wrist, shaft point) with a margin, cut to the tool's pixels. A box over
the whole visible shaft (often across the image to its edge) puts the anchor
that regresses the keypoints far from them, and the keypoints come out tens of
pixels off.

Per image the object mask (0 background, 1 + t grasper t, 100 + b bean b) and
the marker mask are written as PNG, as in the paper's Fig. 5, and the paper's
augmentations are applied from them: background substitution with a random
texture and marker substitution with the rod's texture (inpainted from the shaft).
Validation variants: S1 none, S2 marker substituted, S3 background substituted,
S4 both.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from appliance.errors import ApplianceError
from appliance.geometry.rig import Rig
from appliance.sim import Simulator, SimFrameSet, View
from appliance.sim.motion import random_scene
from appliance.render.renderer import ID_BEAN0, ID_TOOL0
from appliance.geometry.viewpoint import look_at
from appliance.sim.rigs import sim_rig
from appliance.render.scene import Look
from appliance.render.textures import N_FLOORS, random_background
from appliance.skeleton import CLASSES, FLIP_IDX, GRASPER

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
        kp = np.zeros((4, 3))
        vis = truth.visibility[v, t]
        kp[:, :2] = np.where(vis[:, None] > 0, truth.keypoints_2d[v, t], 0.0)
        kp[:, 2] = vis
        kp = order_jaws(kp)
        box = head_box(view.tool_mask(t), kp)
        if box is None:
            continue
        out.append(Instance(0, box, kp))
    for b in range(truth.beans_3d.shape[0]):
        box = _mask_box(view.bean_mask(b), MIN_BEAN_PX)
        if box is None:
            continue
        vis = truth.bean_visibility[v, b]
        c = truth.beans_2d[v, b] if vis > 0 else np.zeros(2)
        out.append(Instance(1, box, np.tile([c[0], c[1], vis], (4, 1))))
    return out


def order_jaws(kp: np.ndarray) -> np.ndarray:
    """Keypoints (4, 3) x y v of a grasper with jaw A the tip left of the image's shaft axis.

    The axis runs from the shaft point to the wrist, or from the wrist to the jaws'
    midpoint when the shaft point is not in the image. Unchanged when a jaw or the
    axis is unknown."""
    kp = np.array(kp, float)
    if not (kp[:3, 2] > 0).all():
        return kp
    wrist = kp[2, :2]
    axis = wrist - kp[3, :2] if kp[3, 2] > 0 else (kp[0, :2] + kp[1, :2]) / 2 - wrist
    if np.hypot(*axis) < 1e-6:
        return kp
    side = [axis[0] * (j[1] - wrist[1]) - axis[1] * (j[0] - wrist[0]) for j in kp[:2, :2]]
    if side[0] < side[1]:
        kp[[0, 1]] = kp[[1, 0]]
    return kp


def order_labels(data: Path) -> dict:
    """Rewrite every grasper label under ``data/labels`` with its jaws ordered (order_jaws)."""
    counts = {"files": 0, "swapped": 0}
    for lab in sorted(Path(data).glob("labels/*/*.txt")):
        lines, changed = [], False
        for line in lab.read_text().splitlines():
            vals = np.array(line.split(), float)
            if int(vals[0]) == 0 and vals.size == 17:
                kp = vals[5:].reshape(4, 3)
                new = order_jaws(kp)
                if not np.array_equal(new, kp):
                    counts["swapped"] += 1
                    changed = True
                    line = " ".join([line.split()[0]] + line.split()[1:5] + [f"{x:.6f}" for x in new.ravel()])
            lines.append(line)
        if changed:
            lab.write_text("\n".join(lines) + "\n")
        counts["files"] += 1
    return counts


def head_box(mask: np.ndarray, kp: np.ndarray, min_px: int = MIN_TOOL_PX):
    """Box (4,) over a grasper's head: in-image keypoints (4, 3) x y v plus a margin,
    cut to the tool mask (H, W). None if the head (jaws or wrist) is not in the image."""
    if not (kp[:3, 2] > 0).any() or mask.sum() < min_px:
        return None
    pts = kp[kp[:, 2] > 0, :2]
    x0, y0 = pts.min(axis=0)
    x1, y1 = pts.max(axis=0)
    m = max(10.0, 0.2 * np.hypot(x1 - x0, y1 - y0))
    h, w = mask.shape
    x0, y0, x1, y1 = max(0, x0 - m), max(0, y0 - m), min(w, x1 + m), min(h, y1 + m)
    inside = mask[int(y0):int(np.ceil(y1)), int(x0):int(np.ceil(x1))]
    ys, xs = np.nonzero(inside)
    if len(xs) < min_px // 2:
        return None
    return np.array([int(x0) + xs.min(), int(y0) + ys.min(), int(x0) + xs.max() + 1,
                     int(y0) + ys.max() + 1], dtype=float)


def relabel(src: Path, dst: Path) -> dict:
    """Rewrite a dataset's grasper boxes as head boxes from its labels and object masks;
    images are hard-linked (copied across file systems)."""
    src, dst = Path(src), Path(dst)
    counts = {"grasper": 0, "dropped": 0, "bean": 0}
    # only split folders: Ultralytics leaves ``<split>.cache`` files beside them
    for split in sorted(p.name for p in (src / "labels").iterdir() if p.is_dir()):
        (dst / "labels" / split).mkdir(parents=True, exist_ok=True)
        (dst / "images").mkdir(parents=True, exist_ok=True)
        # hard links, not a symlinked folder: Ultralytics resolves image paths and would
        # read the labels next to the originals
        (dst / "images" / split).mkdir(parents=True, exist_ok=True)
        for img in (src / "images" / split).glob("*.jpg"):
            out = dst / "images" / split / img.name
            if not out.exists():
                try:
                    os.link(img, out)
                except OSError:
                    shutil.copy2(img, out)
        mask_split = "train" if split == "train" else "S1"  # val masks are stored once, with S1
        for lab in sorted((src / "labels" / split).glob("*.txt")):
            mask = cv2.imread(str(src / "masks" / mask_split / f"{lab.stem}_object.png"), cv2.IMREAD_GRAYSCALE)
            lines, t = [], 0
            for line in lab.read_text().splitlines():
                vals = np.array(line.split(), float)
                if int(vals[0]) == 1:
                    lines.append(line)
                    counts["bean"] += 1
                    continue
                h, w = mask.shape
                kp = vals[5:].reshape(4, 3) * (w, h, 1)
                ids = np.unique(mask[(mask > 0) & (mask < 100)])
                # the instance whose mask holds its keypoints (graspers are numbered 1 + t)
                best = max(ids, key=lambda i: _kp_hits(mask == i, kp), default=None)
                box = None if best is None else head_box(mask == best, kp)
                if box is None:
                    counts["dropped"] += 1
                    continue
                lines += label_lines([Instance(0, box, order_jaws(kp))], w, h)
                counts["grasper"] += 1
            (dst / "labels" / split / lab.name).write_text("\n".join(lines) + ("\n" if lines else ""))
    text = (src / "data.yaml").read_text().replace(str(src.resolve()), str(dst.resolve()))
    (dst / "data.yaml").write_text(text)
    return counts


def _kp_hits(mask: np.ndarray, kp: np.ndarray) -> int:
    h, w = mask.shape
    n = 0
    for x, y, v in kp:
        if v > 0:
            xi, yi = int(round(x)), int(round(y))
            n += int(mask[max(0, yi - 2): yi + 3, max(0, xi - 2): xi + 3].any())
    return n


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


# (marker, background) substitution probability of a training image: the paper's M1-M4.
AUGMENTS = {"none": (0.0, 0.0), "marker": (0.7, 0.0), "background": (0.0, 0.5), "both": (0.7, 0.5)}


def synth(out: Path, images: int, seed: int = 0, val_images: int = 300,
          augment_p: tuple[float, float] = AUGMENTS["both"], progress=True) -> dict:
    """Write the dataset: ``images`` training images (M4 augmentation unless ``augment_p``
    says otherwise) and S1-S4. The substitution draws come from the scene's generator whatever
    the probabilities, so datasets that differ only in ``augment_p`` hold the same scenes.
    ``progress``: a bar on stderr."""
    from tqdm import tqdm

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
        bar = tqdm(total=n, desc=f"dataset {split}", unit="img", disable=not progress, mininterval=2)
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
                bar.update(1)
        bar.close()
        counts[split] = {"images": n, **stats}
    data = {"path": str(out.resolve()), "train": "images/train", "val": "images/S4",
            "kpt_shape": [4, 3], "flip_idx": list(FLIP_IDX),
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


def _read_labels(path: Path, w: int, h: int) -> list[Instance]:
    """A label file's objects in pixels of a w x h image (evaluate.read_labels' parse)."""
    from appliance.lab.evaluate import read_labels

    o = read_labels(path, (h, w))
    return [Instance(int(c), b, k) for c, b, k in zip(o.cls, o.box, o.kpts)]


def crop_instances(insts: list[Instance], x0: int, y0: int, w: int, h: int,
                   min_keep: float = 0.5) -> list[Instance]:
    """Labels of the window (x0, y0, w, h): boxes clipped to it (dropped below
    ``min_keep`` of their area), keypoints outside it marked 0 (x = y = 0)."""
    out = []
    for inst in insts:
        b = inst.box - (x0, y0, x0, y0)
        c = np.clip(b, 0, (w, h, w, h))
        area = max(1e-9, (b[2] - b[0]) * (b[3] - b[1]))
        if (c[2] - c[0]) * (c[3] - c[1]) < min_keep * area or min(c[2] - c[0], c[3] - c[1]) < 3:
            continue
        kp = inst.keypoints.copy()
        kp[:, :2] -= (x0, y0)
        out_of = (kp[:, 2] == 0) | (kp[:, 0] < 0) | (kp[:, 1] < 0) | (kp[:, 0] >= w) | (kp[:, 1] >= h)
        kp[out_of] = 0.0
        if inst.cls == GRASPER and not (kp[:3, 2] > 0).any():
            continue
        out.append(Instance(inst.cls, c, order_jaws(kp) if inst.cls == GRASPER else kp))
    return out


def head_crops(data: Path, size: tuple[int, int] = (320, 256), max_images: int | None = None,
               seed: int = 0, split: str = "train") -> dict:
    """Add native-resolution windows (W, H) around grasper heads to a dataset's split.

    The detector's refine pass runs the model on such windows cut from the full
    frame (no downscaling), so it must see tools at that scale, twice the size
    they have in a letterboxed 640x480 frame. Written next to the originals as
    ``crop<seed>_<stem>.jpg`` (``crop_`` for seed 0); the window's offset from the head is random.
    Only the 320x256 default matches what training sees at native scale: Ultralytics
    resizes every image to the long side of imgsz (320), so a smaller crop would be
    enlarged."""
    data = Path(data)
    rng = np.random.default_rng(seed)
    cw, ch = size
    labels = sorted(p for p in (data / "labels" / split).glob("*.txt") if not p.name.startswith("crop"))
    rng.shuffle(labels)
    n = 0
    for lab in labels:
        if max_images is not None and n >= max_images:
            break
        img_path = data / "images" / split / f"{lab.stem}.jpg"
        img = cv2.imread(str(img_path))
        if img is None:
            continue
        h, w = img.shape[:2]
        insts = _read_labels(lab, w, h)
        tools = [i for i in insts if i.cls == GRASPER]
        if not tools or w < cw or h < ch:
            continue
        tool = tools[rng.integers(len(tools))]
        cx, cy = (tool.box[:2] + tool.box[2:]) / 2
        cx += rng.uniform(-0.25, 0.25) * cw
        cy += rng.uniform(-0.25, 0.25) * ch
        x0 = int(np.clip(round(cx - cw / 2), 0, w - cw))
        y0 = int(np.clip(round(cy - ch / 2), 0, h - ch))
        kept = crop_instances(insts, x0, y0, cw, ch)
        if not any(i.cls == GRASPER for i in kept):
            continue
        stem = f"crop{seed or ''}_{lab.stem}"     # another seed: other windows beside these
        cv2.imwrite(str(data / "images" / split / f"{stem}.jpg"), img[y0:y0 + ch, x0:x0 + cw],
                    [cv2.IMWRITE_JPEG_QUALITY, 93])
        (data / "labels" / split / f"{stem}.txt").write_text("\n".join(label_lines(kept, cw, ch)) + "\n")
        n += 1
    return {"crops": n, "split": split, "size": [cw, ch]}
