"""Where a frame sits in the network input, and which boxes survive: Ultralytics' rectangular
letterbox (its rounding, so our pixels are its pixels) and greedy NMS, for model.py."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def rect_input(frame_hw: tuple[int, int], imgsz: tuple[int, int], stride: int) -> tuple[int, int]:
    """The smallest stride-aligned (H, W) input that holds a frame scaled to fit ``imgsz``.

    As Ultralytics' rectangular letterbox: 640x480 at imgsz 320 -> (256, 320).
    """
    h, w = frame_hw
    r = min(imgsz[0] / h, imgsz[1] / w)
    nh, nw = max(round(h * r), 1), max(round(w * r), 1)
    return (int(np.ceil(nh / stride) * stride), int(np.ceil(nw / stride) * stride))


@dataclass(frozen=True)
class Letterbox:
    """How a frame of ``frame_hw`` sits in the input: scaled to (nh, nw) at (top, left)."""

    frame_hw: tuple[int, int]
    nh: int
    nw: int
    top: int
    left: int

    @classmethod
    def fit(cls, frame_hw: tuple[int, int], input_hw: tuple[int, int]) -> Letterbox:
        h, w = frame_hw
        r = min(input_hw[0] / h, input_hw[1] / w)
        nh, nw = max(round(h * r), 1), max(round(w * r), 1)
        # Ultralytics' rounding, so our pixels are its pixels.
        top = round((input_hw[0] - nh) / 2 - 0.1)
        left = round((input_hw[1] - nw) / 2 - 0.1)
        return cls(frame_hw, nh, nw, top, left)

    @property
    def gain_xy(self) -> tuple[float, float]:
        return self.nw / self.frame_hw[1], self.nh / self.frame_hw[0]


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, max_det: int) -> np.ndarray:
    """Greedy NMS (torchvision semantics: drop IoU > threshold). boxes (N, 4) xyxy -> kept indices."""
    order = np.argsort(-scores, kind="stable")
    if order.size > MATRIX_NMS:
        return _nms_loop(boxes, order, iou_threshold, max_det)
    # A few dozen candidates a view: every pair's IoU at once, then the greedy pass over booleans
    # (a numpy call per kept box cost 10-40 us each; a view's decode is 100 us)
    x0, y0, x1, y1 = boxes[order].T
    area = (x1 - x0) * (y1 - y0)
    iw = np.minimum(x1[:, None], x1) - np.maximum(x0[:, None], x0)
    ih = np.minimum(y1[:, None], y1) - np.maximum(y0[:, None], y0)
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
    over = inter / (area[:, None] + area - inter + 1e-9) > iou_threshold
    keep: list[int] = []
    alive = np.ones(order.size, bool)
    for i in range(order.size):
        if alive[i]:
            keep.append(i)
            if len(keep) >= max_det:
                break
            alive &= ~over[i]
    return order[np.asarray(keep, dtype=np.int64)]


MATRIX_NMS = 1024   # more candidates (an mAP sweep at a low threshold): one box at a time, no N x N matrix


def _nms_loop(boxes: np.ndarray, order: np.ndarray, iou_threshold: float, max_det: int) -> np.ndarray:
    x0, y0, x1, y1 = boxes.T
    area = (x1 - x0) * (y1 - y0)
    keep = []
    while order.size and len(keep) < max_det:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        iw = np.minimum(x1[i], x1[rest]) - np.maximum(x0[i], x0[rest])
        ih = np.minimum(y1[i], y1[rest]) - np.maximum(y0[i], y0[rest])
        inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
        iou = inter / (area[i] + area[rest] - inter + 1e-9)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)
