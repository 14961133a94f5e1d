"""Native-resolution windows and the frame: where a window's detections land.

A window of ``ww`` x ``wh`` pixels is cut from a frame at (x0, y0), without scaling,
by the refine pass (detect.py) and the tracker-guided stage (guided.py). A keypoint or
box side at a window edge that is not also the frame's edge was cut by the window:
the object goes on beyond it.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from appliance.skeleton import GRASPER

if TYPE_CHECKING:
    from appliance.detect.model import Detection


def to_frame(d: Detection, x0: int, y0: int, ww: int, wh: int, fw: int, fh: int,
             edge: float = 2.0) -> Detection:
    """A window's detection in frame pixels; keypoints clipped at a window edge that is not the
    frame's (the point lies beyond the window) get confidence 0."""
    k = d.keypoints
    cut = ((k[:, 0] <= edge) & (x0 > 0)) | ((k[:, 1] <= edge) & (y0 > 0)) | \
        ((k[:, 0] >= ww - edge) & (x0 + ww < fw)) | ((k[:, 1] >= wh - edge) & (y0 + wh < fh))
    box = d.box + (x0, y0, x0, y0)
    kp = k + (x0, y0)
    conf = np.where(cut, 0.0, d.kpt_conf)
    for a in (box, kp, conf):
        a.setflags(write=False)
    return dataclasses.replace(d, box=box, keypoints=kp, kpt_conf=conf)


def head_centre(d: Detection) -> np.ndarray:
    """Centre of the box around the keypoints: where ``observe`` centres a window."""
    return (d.keypoints.min(axis=0) + d.keypoints.max(axis=0)) / 2


def inside(d: Detection, x0: int, y0: int, ww: int, wh: int) -> bool:
    cx, cy = (d.box[0] + d.box[2]) / 2, (d.box[1] + d.box[3]) / 2
    return x0 <= cx < x0 + ww and y0 <= cy < y0 + wh


def merge_refined(first: Detection, cands: list[Detection], x0: int, y0: int, ww: int, wh: int,
                  frame_hw: tuple[int, int], edge: float = 2.0) -> Detection:
    """The first-pass grasper with what its window saw (window pixels, offset x0, y0).

    The window's grasper is the one whose head (jaws, wrist) lies nearest the first
    pass's, within half the first box's diagonal (a window may cut the box, so boxes
    are not compared). It gives the keypoints inside the window and the box sides
    not cut by it."""
    ref = first.keypoints[:3] - (x0, y0)
    gate = 0.5 * float(np.hypot(first.box[2] - first.box[0], first.box[3] - first.box[1])) + 4.0

    def head_dist(c: Detection) -> float:
        k = c.keypoints[:3]
        same = np.linalg.norm(k - ref, axis=1)
        swapped = np.linalg.norm(k[[1, 0, 2]] - ref, axis=1)
        return float(min(same.mean(), swapped.mean()))   # the jaw tips are unordered

    dist = [head_dist(c) for c in cands]
    best = int(np.argmin(dist))
    if dist[best] > gate:
        return first
    c = cands[best]
    fh, fw = frame_hw
    within = (c.keypoints[:, 0] > edge) & (c.keypoints[:, 0] < ww - edge) & \
        (c.keypoints[:, 1] > edge) & (c.keypoints[:, 1] < wh - edge)
    kp = np.where(within[:, None], c.keypoints + (x0, y0), first.keypoints)
    conf = np.where(within, c.kpt_conf, first.kpt_conf)
    # a box side at the window's edge (not the frame's) was cut by the window: keep the first pass's
    cut = np.array([c.box[0] <= edge and x0 > 0, c.box[1] <= edge and y0 > 0,
                    c.box[2] >= ww - edge and x0 + ww < fw, c.box[3] >= wh - edge and y0 + wh < fh])
    b = np.where(cut, first.box, c.box + (x0, y0, x0, y0))
    for a in (b, kp, conf):
        a.setflags(write=False)
    return dataclasses.replace(first, box=b, keypoints=kp, kpt_conf=conf)


def dedupe_tools(dets: list[Detection], radius_px: float) -> list[Detection]:
    """One grasper found twice (two tools' windows overlap) is one: of graspers whose heads lie
    within ``radius_px``, the higher-scoring one is kept; the rest of ``dets`` as it is."""
    tools = sorted((d for d in dets if d.cls == GRASPER), key=lambda d: -d.score)
    kept: list[Detection] = []
    for d in tools:
        if all(np.linalg.norm(head_centre(d) - head_centre(k)) > radius_px for k in kept):
            kept.append(d)
    return kept + [d for d in dets if d.cls != GRASPER]
