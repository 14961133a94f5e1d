"""One background capture in a process of its own, at low priority: the running daemon's refresh
(``pipeline/background_refresh.py``) hands it the loop's frame sets and the tools to mask, and
everything that costs CPU happens here, where the loop does not feel it: decoding the JPEGs,
the masks, the per-view median, the stereo, the mesh and its GLB.

``run(job, conn)`` is the process's target; it reports on ``conn`` (a multiprocessing
Connection): ``("progress", text)`` while it works, then one ``("done", result)`` or
``("failed", text)``. Nothing here touches the daemon's state: the file it writes is a new one,
which the daemon renames into place.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from appliance.config.background import Background
from appliance.geometry.rig import Rig
from appliance.reconstruct.background import reconstruct_background, save_background
from appliance.reconstruct.background.views import clean_views, tool_mask
from appliance.skeleton import GRASPER


class Tool(NamedTuple):
    """A grasper to mask in one view, shaped as a detection for ``tool_mask``: ``box`` (4,)
    x0 y0 x1 y1 px, ``keypoints`` (K, 2) px (NaN: not known)."""

    box: np.ndarray
    keypoints: np.ndarray
    cls: int = GRASPER


@dataclass
class Job:
    """What the process needs: the rig, the stereo's parameters, N frame sets x V views in the
    rig's order (a view's JPEG bytes, its (H, W, 3) pixels, or None where it was missing) and,
    per frame set and view, the tools to mask (empty lists: the tools were withdrawn)."""

    rig: Rig
    params: Background
    views: list[list[bytes | np.ndarray | None]]
    tools: list[list[list[Tool]]]
    out: str                      # the .glb to write (a new file; the daemon renames it into place)
    nice: int = 19


def lower_priority(nice: int) -> None:
    """This process at niceness ``nice`` (never higher priority than it has: that needs root)."""
    now = os.getpriority(os.PRIO_PROCESS, 0)
    if nice > now:
        os.setpriority(os.PRIO_PROCESS, 0, nice)


def decode(view: bytes | np.ndarray | None) -> np.ndarray | None:
    if view is None or isinstance(view, np.ndarray):
        return view
    return cv2.imdecode(np.frombuffer(view, np.uint8), cv2.IMREAD_COLOR)


def views_and_masks(job: Job) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """V images and V masks (True where the box is seen): the median of each view's frames
    where no tool covers a pixel (``views.clean_views``)."""
    images, masks = [], []
    for views, tools in zip(job.views, job.tools):
        ims = [decode(v) for v in views]
        images.append(ims)
        masks.append([np.zeros(1, bool) if im is None else ~tool_mask(t, im.shape[:2], job.params.tool_margin_px)
                      for im, t in zip(ims, tools)])
    return clean_views(images, masks)


def run(job: Job, conn) -> None:
    """The process's target: capture, write ``job.out``, report on ``conn``."""
    lower_priority(job.nice)
    try:
        t0 = time.perf_counter()
        images, masks = views_and_masks(job)
        cap = reconstruct_background(job.rig, images, masks, job.params,
                                     progress=lambda m: conn.send(("progress", m)))
        t1 = time.perf_counter()
        save_background(cap, job.out)
        t2 = time.perf_counter()
        conn.send(("done", {"triangles": int(len(cap.mesh.faces)), "views": len(cap.cameras),
                            "nice": os.getpriority(os.PRIO_PROCESS, 0),
                            "seconds": {"reconstruct": t1 - t0, "write": t2 - t1}}))
    except Exception as exc:  # everything goes back as text: the daemon reports it, the old background stays
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()
