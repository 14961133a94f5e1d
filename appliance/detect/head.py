"""The grasper head model: wrist and both jaw tips again, from a crop turned so that the
shaft points down and scaled so that every head has about one size.

The pose model sees a whole 640x480 view at 256x192 and a tool head some 60 px across;
its wrist is 5-7 px off and its jaw tips collapse towards each other (their spread does
not follow the opening, models/README.md). This second, small model sees only a 96x96
crop, centred ahead of the detected wrist, rotated by the image's shaft direction (shaft
point -> wrist) and scaled by how far the jaws reach from the wrist (``CropGeometry``), so
every head it sees has the same orientation and size: it regresses heatmaps for the wrist,
jaw A (left in the crop, as ``dataset.order_jaws`` names it) and jaw B, read out by
soft-argmax. One batched call per frame set. The model's metadata says which geometry it
was trained on.

Shapes: ``wrist`` and ``axis`` (2,) image px / unit vector; an affine ``M`` (2, 3) maps
image px to crop px; keypoints (3, 2) wrist, jaw A, jaw B.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from appliance.errors import ModelError
from appliance.skeleton import HEAD_SLOTS, JAW_A, JAW_B, SHAFT, WRIST
from appliance.detect.onnx_model import make_session

CROP = 96          # crop side, crop px


@dataclasses.dataclass(frozen=True)
class CropGeometry:
    """Where a head lands in its crop; a head model is trained on, and must be run with, one.

    ``jaw_px`` None: crops at native resolution (scale 1), the first head model's. A number: each
    crop is scaled so that the wrist -> jaw-midpoint distance, as the detection says it, becomes
    this many crop px (clipped to ``scale_range``): a tool close to a camera, its jaws 100 px from
    the wrist, fits the crop as a far one does (at scale 1, 14 % of S4's graspers had a jaw tip
    outside it and came back tens of px off)."""

    ahead_px: float = 24.0           # the crop centre lies this far (crop px) from the wrist towards the jaws
    jaw_px: float | None = None
    scale_range: tuple[float, float] = (0.25, 2.0)

    def scale(self, kp: np.ndarray, conf: np.ndarray, threshold: float, box: np.ndarray | None = None) -> float:
        """Crop px per image px for a detection: keypoints (4, 2), their confidences (4,), box (4,)."""
        if self.jaw_px is None:
            return 1.0
        L = jaw_reach(kp, conf, threshold, box)
        return 1.0 if L is None else float(np.clip(self.jaw_px / max(L, 1.0), *self.scale_range))


NATIVE = CropGeometry()
# what train_head.py trains on. S4, 300 images (models/README.md): jaw reach 34 crop px gave
# grasper pose mAP50:95 0.195 and jaw p90 10.2 px, 28 gave 0.165 / 9.8 px, native crops 0.142 / 29.6
SCALED = CropGeometry(ahead_px=17.0, jaw_px=34.0)
# on S4's labels the shaft point (30 mm behind the wrist) lies 2.76x (median; 2.37-3.43 from
# the 10th to the 90th percentile) as far from the wrist as the jaws' midpoint does; the pose
# model's head box side is 3.1x that distance (median; its log spread 0.55, the jaws' 0.24)
SHAFT_PER_JAW, BOX_PER_JAW = 2.76, 3.1


def jaw_reach(kp: np.ndarray, conf: np.ndarray, threshold: float, box: np.ndarray | None = None) -> float | None:
    """The image's wrist -> jaw-midpoint distance (px): from the jaws, else from the shaft point,
    else from the box; None if none of them is known."""
    if (conf[:3] >= threshold).all():
        return float(np.hypot(*((kp[JAW_A] + kp[JAW_B]) / 2 - kp[WRIST])))
    if conf[WRIST] >= threshold and conf[SHAFT] >= threshold:
        return float(np.hypot(*(kp[WRIST] - kp[SHAFT]))) / SHAFT_PER_JAW
    if box is not None:
        return float(np.sqrt(max((box[2] - box[0]) * (box[3] - box[1]), 0.0))) / BOX_PER_JAW
    return None


def crop_transform(wrist: np.ndarray, axis: np.ndarray, scale: float = 1.0,
                   size: int = CROP, ahead: float = NATIVE.ahead_px) -> np.ndarray:
    """(2, 3) affine image px -> crop px: ``scale`` crop px per image px, the shaft axis
    pointing down (+y) in the crop and the wrist ``ahead`` crop px above the centre. A proper
    rotation (no mirror), so jaw A, left of the image's shaft axis, stays left in the crop."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    R = scale * np.array([[a[1], -a[0]], [a[0], a[1]]])
    c = np.asarray(wrist, float) + (ahead / scale) * a
    return np.hstack([R, (size / 2 - R @ c)[:, None]])


def to_image(M: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Crop px (..., 2) -> image px through the inverse of M (2, 3)."""
    A, t = M[:, :2], M[:, 2]
    return (np.asarray(q, float) - t) @ np.linalg.inv(A).T


def to_crop(M: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Image px (..., 2) -> crop px."""
    return np.asarray(p, float) @ M[:, :2].T + M[:, 2]


def cut(image: np.ndarray, M: np.ndarray, size: int = CROP) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> (size, size, 3) uint8 crop (border replicated)."""
    return cv2.warpAffine(image, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def head_axis(kp: np.ndarray, conf: np.ndarray, threshold: float) -> np.ndarray | None:
    """The image's shaft direction (2,) at a detection (keypoints (4, 2) jaw A, jaw B, wrist,
    shaft point): shaft point -> wrist, else wrist -> jaws' midpoint; None if neither is known."""
    if conf[WRIST] < threshold:
        return None
    jaws = ((kp[JAW_A] + kp[JAW_B]) / 2 - kp[WRIST]
            if conf[JAW_A] >= threshold and conf[JAW_B] >= threshold else None)
    if conf[SHAFT] >= threshold:
        d = kp[WRIST] - kp[SHAFT]
        # a shaft point on the jaws' side of the wrist is a wrong one: the crop would turn the
        # head away (S4, stage-6 pose model: 1 of 144 graspers)
        if jaws is not None and float(d @ jaws) < 0:
            d = jaws
    elif jaws is not None:
        d = jaws
    else:
        return None
    n = float(np.hypot(*d))
    return d / n if n > 1.0 else None


GEOMETRY_KEY = "easyvis_head_crop"   # ONNX metadata: the CropGeometry the model was trained on


def read_geometry(session, path: Path) -> CropGeometry:
    """A head model's crop geometry from its metadata; none written: the first model's (NATIVE)."""
    import json

    raw = session.get_modelmeta().custom_metadata_map.get(GEOMETRY_KEY)
    if raw is None:
        return NATIVE
    try:
        d = json.loads(raw)
        return CropGeometry(float(d["ahead_px"]), None if d["jaw_px"] is None else float(d["jaw_px"]),
                            tuple(float(x) for x in d["scale_range"]))
    except (ValueError, KeyError, TypeError):
        raise ModelError(f"{path}: metadata {GEOMETRY_KEY!r} = {raw!r} is not a crop geometry "
                         "(ahead_px, jaw_px, scale_range); retrain it with `appliance train-head`") from None


def write_geometry(path: Path, geometry: CropGeometry) -> None:
    """Write ``geometry`` into the ONNX file's metadata (train_head.py, after export)."""
    import json

    import onnx

    m = onnx.load(str(path))
    entry = next((p for p in m.metadata_props if p.key == GEOMETRY_KEY), None) or m.metadata_props.add()
    entry.key = GEOMETRY_KEY
    entry.value = json.dumps(dataclasses.asdict(geometry))
    onnx.save(m, str(path))


PEAKS = "peaks"   # the optional second output: (N, 3) each heatmap's largest softmax share


def add_peaks(path: Path) -> None:
    """Give the ONNX head model at ``path`` a second output, ``peaks`` (N, 3): the largest
    share of each keypoint's heatmap softmax, from the same weights (train_head.py, after
    export). The model was never trained to say that no head is there, but a heatmap over an
    empty crop spreads out: on the fake clip (10 views, 300 frame sets) the mean peak is 0.41
    (median) at crops that hold the tool's head and 0.08 at crops that had lost it."""
    import onnx
    from onnx import helper

    m = onnx.load(str(path))
    if any(o.name == PEAKS for o in m.graph.output):
        return
    soft = [n for n in m.graph.node if n.op_type == "Softmax"]
    if len(soft) != 1:
        raise ModelError(f"{path}: expected one Softmax (the heatmaps), found {len(soft)}")
    m.graph.node.append(helper.make_node("ReduceMax", [soft[0].output[0]], [PEAKS], axes=[-1], keepdims=0))
    m.graph.output.append(helper.make_tensor_value_info(PEAKS, onnx.TensorProto.FLOAT, ["n", 3]))
    onnx.checker.check_model(m)
    onnx.save(m, str(path))


class HeadModel:
    """The ONNX head model: ``refine(images, detections)`` moves each grasper's wrist and jaw
    tips in place. Input (N, 3, 96, 96) RGB in [0, 1]; output (N, 3, 2) crop px and, where the
    model has it (``add_peaks``), its heatmaps' peaks (N, 3), whose mean ``refine`` gives each
    grasper as ``head_peak``."""

    def __init__(self, path: str | Path, providers: list[str] | None = None, threads: int = 0):
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: no such head model file; run `appliance train-head` "
                             "or set detector.head_model to \"\" to go without it")
        # the pose model's session options: idle pool threads that spin would take its cores
        # (+5 ms a 5-view frame set here, for 2.5 ms of head model)
        self.session = make_session(self.path, providers or ["CPUExecutionProvider"], threads or 2, spin=False)
        inp, out = self.session.get_inputs()[0], self.session.get_outputs()[0]

        def fits(shape, want):      # a symbolic dimension (a string) fits any size
            return len(shape) == len(want) + 1 and all(not isinstance(a, int) or a == b for a, b in zip(shape[1:], want))

        if not fits(inp.shape, (3, CROP, CROP)) or not fits(out.shape, (3, 2)):
            raise ModelError(f"{self.path}: a head model takes (N, 3, {CROP}, {CROP}) and gives (N, 3, 2); "
                             f"this one takes {inp.shape} and gives {out.shape}")
        self.input_name = inp.name
        self.outputs = [o.name for o in self.session.get_outputs()]
        self.has_peaks = PEAKS in self.outputs
        self.geometry = read_geometry(self.session, self.path)
        self._batch = np.empty((0, 3, CROP, CROP), np.float32)

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 96, 96, 3) uint8 BGR -> (N, 3, 2) crop px and (N,) the mean heatmap peak (NaN
        for a model without peaks)."""
        n = len(crops)
        if self._batch.shape[0] < n:
            self._batch = np.empty((n, 3, CROP, CROP), np.float32)
        np.multiply(crops[..., ::-1].transpose(0, 3, 1, 2), np.float32(1 / 255.0), out=self._batch[:n], casting="unsafe")
        out = self.session.run(None, {self.input_name: self._batch[:n]})
        if not self.has_peaks:
            return out[0], np.full(n, np.nan)
        return out[0], out[self.outputs.index(PEAKS)].mean(axis=1)

    def refine(self, images, detections, threshold: float = 0.3) -> int:
        """Replace, in ``detections`` (per view, lists of dataclasses with .keypoints (4, 2)
        and .kpt_conf (4,), in image px, and .head_peak), every grasper (class 0) by one with
        the head model's wrist and jaw tips and peak. Returns how many were refined."""
        jobs, crops = [], []
        for v, dets in enumerate(detections):
            im = images[v] if v < len(images) else None
            if im is None or not dets:
                continue
            for i, d in enumerate(dets):
                if d.cls != 0:
                    continue
                kp, conf = np.asarray(d.keypoints, float), np.asarray(d.kpt_conf, float)
                a = head_axis(kp, conf, threshold)
                if a is None:
                    continue
                g = self.geometry
                M = crop_transform(kp[WRIST], a, g.scale(kp, conf, threshold, np.asarray(d.box, float)),
                                   ahead=g.ahead_px)
                jobs.append((v, i, d, M))
                crops.append(cut(im, M))
        if not jobs:
            return 0
        q, peaks = self.predict(np.stack(crops))
        for (v, i, d, M), qi, peak in zip(jobs, q, peaks):
            p = to_image(M, qi)
            kp = np.array(d.keypoints, float)
            kp[list(HEAD_SLOTS)] = p                      # the head's outputs, into the skeleton's slots
            kp.setflags(write=False)
            detections[v][i] = dataclasses.replace(d, keypoints=kp, head_peak=float(peak))
        return len(jobs)
