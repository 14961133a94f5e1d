"""The simulated box trainer: scenes, trocar camera arrays, rendering and exact ground truth."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from appliance.geometry.rig import Rig
from appliance.render.renderer import ID_BEAN0, ID_TOOL0, Renderer, View
from appliance.render.scene import Bean, Grasper, Look, Scene
from appliance.sim.effects import CameraEffects
from appliance.skeleton import KEYPOINTS

VISIBLE, OCCLUDED, OUTSIDE = 2, 1, 0


@dataclass(frozen=True)
class GroundTruth:
    """Exact truth of one frame set. V views, T graspers, B beans.

    keypoints_3d: (T, 4, 3) mm; keypoints_2d: (V, T, 4, 2) px (distortion applied);
    visibility: (V, T, 4) 2 visible, 1 in the image but occluded, 0 outside the image;
    beans_3d: (B, 3) mm; beans_2d: (V, B, 2) px; bean_visibility: (V, B).
    """

    keypoints_3d: np.ndarray
    keypoints_2d: np.ndarray
    visibility: np.ndarray
    beans_3d: np.ndarray
    beans_2d: np.ndarray
    bean_visibility: np.ndarray
    opening_deg: np.ndarray     # (T,)
    shaft_axis: np.ndarray      # (T, 3) unit, wrist -> handle


@dataclass(frozen=True)
class SimFrameSet:
    views: tuple[View, ...]
    truth: GroundTruth
    scene: Scene

    @property
    def images(self) -> list[np.ndarray]:
        return [v.image for v in self.views]


def _visibility(uv: np.ndarray, view: View, ids_ok) -> np.ndarray:
    """(N,) visibility codes of pixel positions uv (N, 2) in one view."""
    h, w = view.ids.shape
    out = np.zeros(len(uv), np.uint8)
    for i, (u, v) in enumerate(uv):
        if not (np.isfinite(u) and -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
            continue
        x, y = int(round(u)), int(round(v))
        patch = view.ids[max(0, y - 1): y + 2, max(0, x - 1): x + 2]
        out[i] = VISIBLE if ids_ok(patch, i).any() else OCCLUDED
    return out


class Simulator:
    """Renders scenes through a rig and computes their ground truth."""

    def __init__(self, rig: Rig, renderer: Renderer | None = None, effects: CameraEffects | None = None,
                 seed: int = 0):
        self.rig = rig
        w, h = rig.cameras[0].size
        if any(tuple(c.size) != (w, h) for c in rig.cameras):
            raise ValueError("the simulator needs one image size for all cameras")
        self.renderer = renderer or Renderer(w, h)
        self.effects = effects              # what the cameras do to the image (effects.py), or None
        self.rng = np.random.default_rng(seed)

    def render(self, scene: Scene, look: Look = Look()) -> SimFrameSet:
        views = tuple(self.renderer.render(scene, cam, look) for cam in self.rig.cameras)
        if self.effects is not None:
            views = tuple(dataclasses.replace(v, image=self.effects.apply(v.image, v.ids, self.rng)) for v in views)
        return SimFrameSet(views, self.truth(scene, views), scene)

    def truth(self, scene: Scene, views) -> GroundTruth:
        V, T, B = len(self.rig), len(scene.graspers), len(scene.beans)
        k3 = scene.grasper_keypoints()
        b3 = scene.bean_centers()
        k2 = np.zeros((V, T, 4, 2))
        vis = np.zeros((V, T, 4), np.uint8)
        b2 = np.zeros((V, B, 2))
        bvis = np.zeros((V, B), np.uint8)
        for v, (cam, view) in enumerate(zip(self.rig.cameras, views)):
            if T:
                uv = cam.project(k3.reshape(-1, 3)).reshape(T, 4, 2)
                k2[v] = uv
                tool = lambda patch, i: (patch >= ID_TOOL0 + 10 * (i // 4)) & (patch < ID_TOOL0 + 10 * (i // 4) + 10)  # noqa: E731
                vis[v] = _visibility(uv.reshape(-1, 2), view, tool).reshape(T, 4)
            if B:
                uv = cam.project(b3)
                b2[v] = uv
                bvis[v] = _visibility(uv, view, lambda patch, i: patch == ID_BEAN0 + i)
        opening = np.array([g.opening_deg for g in scene.graspers])
        axes = np.array([g.axis for g in scene.graspers]).reshape(T, 3)
        return GroundTruth(k3, k2, vis, b3, b2, bvis, opening, axes)


__all__ = ["Simulator", "SimFrameSet", "GroundTruth", "Renderer", "View", "Scene", "Grasper",
           "Bean", "Look", "CameraEffects", "KEYPOINTS", "VISIBLE", "OCCLUDED", "OUTSIDE"]
