"""The head model following a tracked tool alone (guided.py, ``pose_every``): where its crop goes,
which crops are read a second time, and which of the wrists it finds are still that tool.

Plain data in and out: images (H, W, 3) or None per view, ``axes[t][v]`` the (2, 2) wrist and
shaft px where tool t is expected in view v, Detections per view.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from appliance.detect.model import Detection
from appliance.skeleton import GRASPER, WRIST


def placed(images, follow: list[tuple[int, int]], axes: list[np.ndarray]) -> list[list[Detection]]:
    """Per view a stand-in grasper for each (tool, view) of ``follow`` at its expected wrist and
    shaft: the head model cuts its crop around that (head.py) and puts the keypoints it finds there."""
    out: list[list[Detection]] = [[] for _ in images]
    for t, v in follow:
        if images[v] is not None:
            wrist, shaft = axes[t][v]
            kp = np.array([wrist, wrist, wrist, shaft])
            box = np.concatenate([wrist, wrist]) + [-40.0, -40.0, 40.0, 40.0]
            out[v].append(Detection(GRASPER, 0.5, box, kp, np.array([0.0, 0.0, 1.0, 1.0])))
    return out


def moved(found: list[list[Detection]], starts: list[list[np.ndarray]], settle_px: float) -> list[list[int]]:
    """Per view the followed graspers whose wrist landed more than ``settle_px`` from where their
    crop was placed (``starts``): only those are read again, from a crop placed where it landed."""
    return [[i for i, (d, p) in enumerate(zip(ds, ps)) if np.hypot(*(d.keypoints[WRIST] - p)) > settle_px]
            for ds, ps in zip(found, starts)]


def kept(images, found: list[list[Detection]], starts: list[list[np.ndarray]], reach_px: float,
         min_peak: float) -> list[list[Detection]]:
    """The followed graspers as detections, their shaft points left out (kpt_conf 0: the tracker's,
    not a measurement); a wrist found more than ``reach_px`` from where the tool was, or off the
    image, or a head the head model is unsure of (mean peak below ``min_peak``), is not this tool."""
    out = []
    for v, (dets, start) in enumerate(zip(found, starts)):
        fh, fw = images[v].shape[:2] if images[v] is not None else (0, 0)
        out.append([dataclasses.replace(d, kpt_conf=np.array([0.9, 0.9, 0.9, 0.0]),
                                        box=np.concatenate([d.keypoints[:3].min(axis=0) - 8,
                                                            d.keypoints[:3].max(axis=0) + 8]))
                    for d, p in zip(dets, start)
                    if np.hypot(*(d.keypoints[WRIST] - p)) <= reach_px
                    and not d.head_peak < min_peak      # NaN: a model without peaks
                    and 0 <= d.keypoints[WRIST, 0] < fw and 0 <= d.keypoints[WRIST, 1] < fh])
    return out
