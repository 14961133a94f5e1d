"""Render: the reconstructed tools posed over the background, from virtual viewpoints.

The grasper model is posed from its 3D skeleton: the shaft along the measured
direction, rolled so the jaws open in the plane of the two jaw tips, opened to
the measured angle. The background is the simulated box, or any mesh trimesh
loads (e.g. an offline SfM/MVS reconstruction of the real box).

Degrade levels, in the order the loop applies them when rendering and publishing
a frame's views takes longer than the frame budget: 0 every viewpoint at full
size; 1 only the first viewpoint; 2 the first at half resolution; 3 the first at
half resolution, every other frame.

Viewpoints come from the config and, at run time, from displays (``set_viewpoint``), which
refuses one it could not render (``ControlRefused``, with why). A viewpoint whose camera still
cannot be built when it is drawn is dropped with a logged reason; the others render on.
"""
from __future__ import annotations

import logging
import threading
from pathlib import Path

import cv2
import numpy as np
import trimesh

from appliance.config import Render as RenderConfig
from appliance.config import Viewpoint
from appliance.errors import ControlRefused, RenderError
from appliance.logs import Throttled, fields
from appliance.render.gl import create_context
from appliance.reconstruct.reconstructor import Reconstruction
from appliance.geometry.rig import Camera
from appliance.render.lens import LensWarp
from appliance.render.renderer import Renderer
from appliance.geometry.viewpoint import intrinsics, look_at
from appliance.render.scene import Bean, Grasper, Look, Scene

MAX_LEVEL = 3

log = logging.getLogger(__name__)


def viewpoint_camera(vp: Viewpoint, scale: float = 1.0) -> Camera:
    w, h = max(16, int(vp.width * scale)), max(16, int(vp.height * scale))
    R, t = look_at(vp.eye, vp.target, vp.up)
    return Camera(vp.name, (w, h), intrinsics(w, h, vp.fov_deg), np.zeros(5), R, t)


def scene_from_reconstruction(rec: Reconstruction, marker: bool = False) -> Scene:
    graspers = []
    for t in rec.tools:
        k, u = t.keypoints_mm, t.shaft_dir
        if not (np.isfinite(k[2]).all() and np.isfinite(u).all()):
            continue
        axis = -u  # wrist -> handle
        port = k[2] + 250.0 * axis
        g0 = Grasper(tuple(k[2]), tuple(port), 0.0, 0.0)
        T0 = g0.transform()
        roll = 0.0
        if np.isfinite(k[:2]).all():
            d = k[1] - k[0]
            d -= (d @ axis) * axis
            if np.linalg.norm(d) > 1e-6:
                roll = float(np.degrees(np.arctan2(d @ T0[:3, 1], d @ T0[:3, 0])))
        opening = t.jaw_angle_deg if np.isfinite(t.jaw_angle_deg) else 20.0
        graspers.append(Grasper(tuple(k[2]), tuple(port), roll, float(opening)))
    beans = tuple(Bean(tuple(b.position_mm)) for b in rec.beans)
    return Scene(graspers=tuple(graspers), beans=beans, marker=marker)


def load_background(spec: str, resolve) -> trimesh.Trimesh | None:
    if spec == "sim":
        return None
    path = Path(resolve(spec))
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise RenderError(f"render.background: cannot load {path}: {exc}; give a PLY/OBJ/GLB "
                          f"mesh in millimetres or \"sim\"") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise RenderError(f"render.background: {path} has no triangles")
    return mesh


def camera_problem(vp: Viewpoint) -> str:
    """Why no camera can be built for ``vp`` ("" when one can)."""
    try:
        with np.errstate(invalid="ignore", divide="ignore"):    # NaN is what we are looking for
            cam = viewpoint_camera(vp)
    except Exception as exc:  # Camera checks R, t, K and raises its own errors
        return f"{type(exc).__name__}: {exc}"
    if not (np.isfinite(cam.R).all() and np.isfinite(cam.t).all() and np.isfinite(cam.K).all()):
        return "its pose or intrinsics are not finite"
    return ""


class NovelViews:
    """Renders the virtual viewpoints of the config; thread-safe viewpoint updates.

    ``bounds_mm``: ((3,) low, (3,) high) corners of the box a display's eye and target must lie
    in (None: anywhere); ``cfg.max_viewpoints`` caps how many there are.
    """

    def __init__(self, cfg: RenderConfig, background: trimesh.Trimesh | None = None, ctx=None,
                 look: Look = Look(), bounds_mm: tuple[np.ndarray, np.ndarray] | None = None):
        self.ctx = ctx or create_context()
        self.background = background
        self.look = look
        self.viewpoints: list[Viewpoint] = list(cfg.viewpoints)
        self.max_viewpoints = cfg.max_viewpoints
        self.bounds_mm = None if bounds_mm is None else tuple(np.asarray(b, float) for b in bounds_mm)
        self.dropped: list[str] = []        # why each dropped viewpoint was dropped
        self._throttle = Throttled()
        self._lock = threading.Lock()
        self._renderers: dict[tuple[int, int], Renderer] = {}
        self._static: dict[str, tuple[tuple, object]] = {}  # viewpoint -> (its pose and size, box layer)
        self._frame = 0
        self._lenses: dict[str, LensWarp] = {}   # real camera -> its lens maps

    def set_background(self, mesh: trimesh.Trimesh | None) -> None:
        """Draw ``mesh`` as the box from the next frame on (None: the simulated box). Call it from
        the thread that renders (the GL context's)."""
        self.background = mesh
        for r in self._renderers.values():
            r.set_background(mesh)
        for _, layer in self._static.values():
            layer.release()
        self._static.clear()

    def _renderer(self, w: int, h: int) -> Renderer:
        if (w, h) not in self._renderers:
            self._renderers[(w, h)] = Renderer(w, h, ctx=self.ctx, background=self.background)
        return self._renderers[(w, h)]

    def set_viewpoint(self, name: str, eye, target, fov_deg: float) -> bool:
        """Move viewpoint ``name``, or add it (True) below ``max_viewpoints``; ControlRefused otherwise.

        Called from a Zenoh thread; the render thread picks the change up at its next frame.
        """
        eye, target = tuple(float(v) for v in eye), tuple(float(v) for v in target)
        if self.bounds_mm is not None:
            lo, hi = self.bounds_mm
            for what, p in (("eye", eye), ("target", target)):
                if not ((np.asarray(p) >= lo) & (np.asarray(p) <= hi)).all():
                    raise ControlRefused(
                        f"viewpoint {name!r}: {what} {list(p)} mm is outside the box it may look from "
                        f"({np.round(lo).tolist()} to {np.round(hi).tolist()} mm; "
                        f"render.viewpoint_margin_mm)")
        update = dict(eye=eye, target=target, fov_deg=float(fov_deg))
        with self._lock:
            index = next((i for i, vp in enumerate(self.viewpoints) if vp.name == name), None)
            if index is None and len(self.viewpoints) >= self.max_viewpoints:
                raise ControlRefused(
                    f"viewpoint {name!r}: there are already {len(self.viewpoints)} viewpoints "
                    f"(render.max_viewpoints = {self.max_viewpoints}); move one of "
                    f"{[vp.name for vp in self.viewpoints]} instead")
            if index is not None:
                new = self.viewpoints[index].model_copy(update=update)
            else:
                base = self.viewpoints[0] if self.viewpoints else Viewpoint(name=name, eye=eye)
                new = base.model_copy(update=dict(update, name=name))
            problem = camera_problem(new)
            if problem:
                raise ControlRefused(f"viewpoint {name!r}: no camera can be built: {problem}")
            if index is None:
                self.viewpoints.append(new)
            else:
                self.viewpoints[index] = new
            return index is None

    def _drop(self, vp: Viewpoint, why: str) -> None:
        """Take a viewpoint that cannot be drawn out of the list (if nobody has moved it since)."""
        with self._lock:
            if vp in self.viewpoints:
                self.viewpoints.remove(vp)
        cached = self._static.pop(vp.name, None)
        if cached is not None:
            cached[1].release()
        if len(self.dropped) < 100:
            self.dropped.append(f"{vp.name}: {why}")
        log.warning("viewpoint %r dropped: %s", vp.name, why, extra=fields(viewpoint=vp.name))

    def render(self, rec: Reconstruction, level: int = 0,
               only: set[str] | None = None) -> list[tuple[str, np.ndarray]]:
        """[(viewpoint name, (H, W, 3) BGR image)] at a degrade level; ``only``: just these
        viewpoints (None: all)."""
        self._frame += 1
        with self._lock:
            vps = [vp for vp in self.viewpoints if only is None or vp.name in only]
        if not vps or (level >= 3 and self._frame % 2):
            return []
        if level >= 1:
            vps = vps[:1]
        scale = 0.5 if level >= 2 else 1.0
        scene = scene_from_reconstruction(rec)
        out, failed = [], None
        for vp in vps:
            try:
                with np.errstate(invalid="ignore", divide="ignore"):
                    cam = viewpoint_camera(vp, scale)
            except Exception as exc:   # e.g. a config viewpoint with eye == target: drop it, go on
                self._drop(vp, f"no camera can be built: {type(exc).__name__}: {exc}")
                continue
            try:
                r = self._renderer(*cam.size)
                out.append((vp.name, r.render(scene, cam, self.look,
                                              static=self._static_layer(vp, cam, r)).image))
            except Exception as exc:   # one view failing this frame must not cost the others theirs
                failed = exc
                self._throttle.warning(log, vp.name, "viewpoint %r not rendered: %s: %s", vp.name,
                                       type(exc).__name__, exc, extra=fields(viewpoint=vp.name))
        if failed is not None and not out:
            raise failed               # nothing rendered: the loop counts and reports it
        return out

    def _static_layer(self, vp: Viewpoint, cam: Camera, renderer: Renderer):
        """The box from this viewpoint, drawn again only when the viewpoint moves or resizes."""
        key = (tuple(vp.eye), tuple(vp.target), tuple(vp.up), vp.fov_deg, cam.size)
        cached = self._static.get(vp.name)
        if cached is None or cached[0] != key:
            if cached is not None:
                cached[1].release()
            cached = self._static[vp.name] = (key, renderer.static_layer(cam, self.look))
        return cached[1]

    def backproject(self, rec: Reconstruction, cameras: list[Camera], images: list[np.ndarray | None],
                    alpha: float = 0.6) -> list[tuple[str, np.ndarray]]:
        """The paper's Fig. 6: the reconstruction rendered from each real camera, blended
        over that camera's image where a tool or bean was drawn, through the camera's lens
        (its distortion: ``render/lens.py``)."""
        scene = scene_from_reconstruction(rec)
        out = []
        for cam, img in zip(cameras, images):
            if img is None:
                continue
            lens = self._lens(cam)
            view = self._renderer(*lens.canvas.size).render(scene, lens.canvas, self.look, draw_box=False)
            drawn, ids = lens.apply(view.image, view.ids)
            fg = (ids > 0)[..., None]
            blend = cv2.addWeighted(img, 1 - alpha, drawn, alpha, 0)
            out.append((cam.name, np.where(fg, blend, img)))
        return out

    def _lens(self, cam: Camera) -> LensWarp:
        """The lens maps of a real camera, made once (a recalibrated camera gets new ones)."""
        lens = self._lenses.get(cam.name)
        if lens is None or lens.camera is not cam:
            lens = self._lenses[cam.name] = LensWarp(cam)
        return lens
