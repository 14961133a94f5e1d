"""Off-screen renderer of a box scene (moderngl on EGL).

One renderer serves the simulator (the fake cameras' images and their ground
truth) and the daemon (novel views of the reconstructed scene). For each view it
returns the BGR image and an id buffer from which the object and marker masks
and keypoint visibility follow.

Id buffer values: 0 nothing, 1 box, 2 cup, 10 + 10 t + part for grasper t
(part 0 shaft, 1 wrist, 2 jaws, 3 marker band, 4 jaw tips), 100 + b for bean b.

A background mesh with colours of its own (a texture, or vertex colours, e.g. one
``appliance background capture`` wrote) is drawn as photographed: its colours
already hold the box's light, so it is not lit again. One without is shaded grey.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import moderngl
import numpy as np
import trimesh

from appliance.errors import RenderError
from appliance.render.gl import create_context, finish
from appliance.geometry.rig import Camera
from appliance.render import meshes
from appliance.render.scene import Look, Scene
from appliance.render.textures import N_FLOORS, texture

ID_BOX, ID_CUP, ID_TOOL0, ID_BEAN0 = 1, 2, 10, 100
PART_SHAFT, PART_WRIST, PART_JAW, PART_MARKER, PART_TIP = 0, 1, 2, 3, 4

_VS = """
#version 330
uniform mat4 mvp; uniform mat4 model; uniform mat3 nmat;
in vec3 in_pos; in vec3 in_normal; in vec2 in_uv; in vec3 in_color;
out vec3 v_pos; out vec3 v_n; out vec2 v_uv; out vec3 v_color;
void main() {
  vec4 w = model * vec4(in_pos, 1.0);
  v_pos = w.xyz; v_n = nmat * in_normal; v_uv = in_uv; v_color = in_color;
  gl_Position = mvp * vec4(in_pos, 1.0);
}"""
_FS = """
#version 330
uniform vec3 color; uniform bool use_tex; uniform sampler2D tex;
uniform vec3 light_dir; uniform vec3 eye; uniform float intensity; uniform float ambient;
uniform float shininess; uniform float obj_id; uniform bool use_vcolor; uniform bool unlit;
in vec3 v_pos; in vec3 v_n; in vec2 v_uv; in vec3 v_color;
layout(location = 0) out vec4 f_color; layout(location = 1) out float f_id;
void main() {
  vec3 base = use_tex ? texture(tex, v_uv).rgb : (use_vcolor ? v_color : color);
  if (unlit) { f_color = vec4(base, 1.0); f_id = obj_id / 255.0; return; }
  vec3 n = normalize(v_n);
  vec3 to_eye = normalize(eye - v_pos);
  if (dot(n, to_eye) < 0.0) n = -n;
  vec3 l = normalize(light_dir);
  // a head light at the camera (the laparoscope's) plus one fixed light
  float diff = max(dot(n, l), 0.0) * 0.5 + max(dot(n, to_eye), 0.0) * 0.6;
  float spec = shininess > 0.0 ? pow(max(dot(reflect(-to_eye, n), to_eye), 0.0), shininess) : 0.0;
  float falloff = clamp(250.0 / length(eye - v_pos), 0.6, 1.4);
  vec3 c = base * (ambient + intensity * falloff * diff) + 0.35 * spec * intensity;
  f_color = vec4(clamp(c, 0.0, 1.0), 1.0);
  f_id = obj_id / 255.0;
}"""


@dataclass(frozen=True)
class View:
    """One rendered view: image (H, W, 3) uint8 BGR, ids (H, W) uint8; depth (H, W) float32 mm
    along the camera's z, NaN where nothing was drawn (only when asked for: ``render(depth=True)``)."""

    image: np.ndarray
    ids: np.ndarray
    depth: np.ndarray | None = None

    def tool_mask(self, t: int) -> np.ndarray:
        lo = ID_TOOL0 + 10 * t
        return (self.ids >= lo) & (self.ids < lo + 10)

    def marker_mask(self, t: int | None = None) -> np.ndarray:
        if t is None:
            return (self.ids >= ID_TOOL0) & (self.ids < ID_BEAN0) & (self.ids % 10 == PART_MARKER)
        return self.ids == ID_TOOL0 + 10 * t + PART_MARKER

    def bean_mask(self, b: int) -> np.ndarray:
        return self.ids == ID_BEAN0 + b


NEAR_MM, FAR_MM = 2.0, 2000.0


def gl_projection(K: np.ndarray, width: int, height: int, near: float = NEAR_MM, far: float = FAR_MM):
    """OpenCV intrinsics -> GL projection. Pixel centres: OpenCV's integer (u, v) is
    the centre of pixel u, hence the half-pixel shift."""
    fx, fy, s, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    return np.array([
        [2 * fx / width, -2 * s / width, (width - 2 * cx) / width, 0],
        [0, 2 * fy / height, (2 * cy - height) / height, 0],
        [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, -1, 0]])


_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class Renderer:
    """Renders Scenes from cameras at one fixed image size."""

    def __init__(self, width: int = 640, height: int = 480, ctx: moderngl.Context | None = None,
                 background: trimesh.Trimesh | None = None):
        self.width, self.height = width, height
        self.ctx = ctx or create_context()
        self.prog = self.ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self._color = self.ctx.texture((width, height), 4)
        self._ids = self.ctx.texture((width, height), 1, dtype="f1")
        self._depth = self.ctx.depth_renderbuffer((width, height))
        self.fbo = self.ctx.framebuffer([self._color, self._ids], self._depth)
        self._ids_fbo = self.ctx.framebuffer([self._ids])
        self._vaos: dict[str, moderngl.VertexArray] = {}
        for name in ("shaft", "marker_band", "wrist", "jaw", "jaw_tip", "bean", "cup", "floor", "walls"):
            self._vaos[name] = self._upload(getattr(meshes, name)())
        self.background = None
        self._background_tex: moderngl.Texture | None = None
        self._background_vcolor = False
        if background is not None:
            self.set_background(background)
        self._floors: dict[int, moderngl.Texture] = {}

    def set_background(self, mesh: trimesh.Trimesh | None) -> None:
        """Draw ``mesh`` (rig frame, mm) instead of the simulated box from now on; None: the box.
        Its texture or vertex colours are drawn as photographed."""
        old = self._vaos.pop("background", None)
        if old is not None:
            old.release()
        if self._background_tex is not None:
            self._background_tex.release()
        self.background, self._background_tex, self._background_vcolor = None, None, False
        if mesh is None:
            return
        image = mesh_texture(mesh)
        captured = image is not None or mesh_corner_colors(mesh) is not None
        self._vaos["background"] = self._upload(mesh, lit=not captured)
        if image is not None:
            h, w = image.shape[:2]
            tex = self.ctx.texture((w, h), 3, np.ascontiguousarray(image[::-1]).tobytes())
            tex.build_mipmaps()
            self._background_tex = tex
        self._background_vcolor = image is None and mesh_corner_colors(mesh) is not None
        self.background = mesh

    def _upload(self, mesh: trimesh.Trimesh, lit: bool = True) -> moderngl.VertexArray:
        """The mesh's faces unrolled into one vertex buffer (position, normal, uv, colour).
        ``lit``: False for a mesh drawn as photographed, which needs no normals (on a captured
        background of 400 000 triangles, trimesh's vertex normals were most of a 1.8 s upload)."""
        if len(mesh.faces) == 0:
            raise RenderError("cannot render an empty mesh")
        f = mesh.faces.reshape(-1)
        # written column by column into float32: a captured background's buffer is 50 MB, and
        # stacking it in float64 first held several times that at once
        data = np.zeros((len(f), 11), "f4")
        data[:, 0:3] = mesh.vertices[f]
        if lit:
            data[:, 3:6] = mesh.vertex_normals[f]
        uv = getattr(mesh.visual, "uv", None)
        if uv is not None and len(uv) == len(mesh.vertices):
            data[:, 6:8] = np.asarray(uv)[f]
        rgb = mesh_corner_colors(mesh)
        data[:, 8:11] = 1.0 if rgb is None else rgb
        vbo = self.ctx.buffer(data)
        return self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 2f 3f", "in_pos", "in_normal", "in_uv",
                                                  "in_color")])

    def _floor_texture(self, kind: int) -> moderngl.Texture:
        kind %= N_FLOORS
        if kind not in self._floors:
            tex = self.ctx.texture((512, 512), 3, np.ascontiguousarray(texture(kind)[::-1]).tobytes())
            tex.build_mipmaps()
            tex.repeat_x = tex.repeat_y = True
            self._floors[kind] = tex
        return self._floors[kind]

    def _draw_mesh(self, name: str, model: np.ndarray, vp: np.ndarray, color, obj_id: int,
              shininess: float = 0.0, tex: moderngl.Texture | None = None, vcolor: bool = False,
              unlit: bool = False) -> None:
        p = self.prog
        p["mvp"].write((vp @ model).T.astype("f4").tobytes())
        p["model"].write(model.T.astype("f4").tobytes())
        nmat = np.linalg.inv(model[:3, :3]).T
        p["nmat"].write(nmat.T.astype("f4").tobytes())
        p["color"].value = tuple(float(c) for c in color)
        p["use_tex"].value = tex is not None
        p["use_vcolor"].value = vcolor
        p["unlit"].value = unlit
        if tex is not None:
            tex.use(0)
            p["tex"].value = 0
        p["shininess"].value = shininess
        p["obj_id"].value = float(obj_id)
        self._vaos[name].render()

    def static_layer(self, camera: Camera, look: Look = Look(),
                     cups_mm: tuple[tuple[float, float], ...] = Scene((), ()).cups_mm) -> moderngl.Framebuffer:
        """The box alone (the background mesh, or floor, walls and cups) as seen by ``camera``,
        colour and depth, for ``render(static=...)`` to start from while the camera stays.
        On llvmpipe the box's lit, textured pixels are most of a frame's cost."""
        size = (self.width, self.height)
        fbo = self.ctx.framebuffer([self.ctx.texture(size, 4), self.ctx.texture(size, 1, dtype="f1")],
                                   self.ctx.depth_renderbuffer(size))
        self._draw(Scene((), (), cups_mm=cups_mm), camera, look, True, fbo)
        return fbo

    def render(self, scene: Scene, camera: Camera, look: Look = Look(),
               draw_box: bool = True, static: moderngl.Framebuffer | None = None,
               depth: bool = False) -> View:
        """Render ``scene`` as seen by ``camera`` (its K, R, t; its size must match). ``static``:
        a ``static_layer`` of this camera and look to draw the moving parts over (the box's
        pixels then read id 0). ``depth``: also read the depth buffer back (``View.depth``).
        The camera is drawn as a pinhole: its lens distortion is not applied here."""
        self._draw(scene, camera, look, draw_box, self.fbo, static)
        finish()
        h, w = self.height, self.width
        rgb = np.frombuffer(self.fbo.read(components=3, attachment=0), np.uint8).reshape(h, w, 3)
        ids = np.frombuffer(self.fbo.read(components=1, attachment=1), np.uint8).reshape(h, w)
        z = None
        if depth:
            d = np.frombuffer(self.fbo.read(components=1, attachment=-1, dtype="f4"), np.float32).reshape(h, w)
            z = linear_depth(cv2.flip(d, 0))
        # GL's rows run bottom-up and it reads RGB: OpenCV turns both without the GIL (numpy's
        # strided copy held it for 2 ms a 640x480 view, stalling the detect thread)
        return View(cv2.cvtColor(cv2.flip(rgb, 0), cv2.COLOR_RGB2BGR), cv2.flip(ids, 0), z)

    def _draw(self, scene: Scene, camera: Camera, look: Look, draw_box: bool,
              fbo: moderngl.Framebuffer, static: moderngl.Framebuffer | None = None) -> None:
        if tuple(camera.size) != (self.width, self.height):
            raise RenderError(f"camera {camera.name!r} is {camera.size[0]}x{camera.size[1]} but "
                              f"this renderer draws {self.width}x{self.height}")
        V = np.eye(4)
        V[:3, :3], V[:3, 3] = camera.R, camera.t
        vp = gl_projection(camera.K, self.width, self.height) @ _CV_TO_GL @ V
        ctx = self.ctx
        fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        if static is not None:
            # the blit copies colour and depth, and the colour into every attachment: clear the ids
            ctx.copy_framebuffer(fbo, static)
            self._ids_fbo.clear(0.0, 0.0, 0.0, 0.0)
            fbo.use()
            draw_box = False
        else:
            fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        p = self.prog
        p["light_dir"].value = tuple(float(v) for v in look.light_dir)
        p["eye"].value = tuple(float(v) for v in camera.center)
        p["intensity"].value = float(look.light_intensity)
        p["ambient"].value = float(look.ambient)
        eye4 = np.eye(4)
        if draw_box:
            if self.background is not None:
                captured = self._background_tex is not None or self._background_vcolor
                self._draw_mesh("background", eye4, vp, (0.6, 0.6, 0.6), ID_BOX, tex=self._background_tex,
                                vcolor=self._background_vcolor, unlit=captured)
            else:
                self._draw_mesh("floor", eye4, vp, (1, 1, 1), ID_BOX,
                           tex=self._floor_texture(look.floor_texture))
                # walls face inwards: culling their back faces lets a viewpoint outside
                # the box look in through the near wall
                ctx.enable(moderngl.CULL_FACE)
                self._draw_mesh("walls", eye4, vp, look.wall_color, ID_BOX)
                ctx.disable(moderngl.CULL_FACE)
                for cx, cy in scene.cups_mm:
                    T = np.eye(4)
                    T[:2, 3] = (cx, cy)
                    self._draw_mesh("cup", T, vp, look.cup_color, ID_CUP, shininess=20)
        for b, bean in enumerate(scene.beans):
            self._draw_mesh("bean", bean.transform(), vp, bean.color, ID_BEAN0 + b, shininess=30)
        for t, g in enumerate(scene.graspers):
            T = g.transform()
            base = ID_TOOL0 + 10 * t
            self._draw_mesh("shaft", T, vp, look.tool_color, base + PART_SHAFT, shininess=40)
            self._draw_mesh("wrist", T, vp, look.jaw_color, base + PART_WRIST, shininess=60)
            for J in meshes.jaw_transforms(g.opening_deg):
                self._draw_mesh("jaw", T @ J, vp, look.jaw_color, base + PART_JAW, shininess=60)
                self._draw_mesh("jaw_tip", T @ J, vp, look.jaw_color, base + PART_TIP, shininess=60)
            if scene.marker:
                self._draw_mesh("marker_band", T, vp, look.marker_color, base + PART_MARKER, shininess=10)

    def release(self) -> None:
        self.set_background(None)
        self.fbo.release()
        self._ids_fbo.release()
        for v in self._vaos.values():
            v.release()


def linear_depth(window_depth: np.ndarray, near: float = NEAR_MM, far: float = FAR_MM) -> np.ndarray:
    """GL window depth (H, W) in [0, 1] -> depth along the camera's z (mm), NaN where cleared (1)."""
    zn = 2.0 * window_depth.astype(np.float64) - 1.0
    with np.errstate(divide="ignore"):
        z = 2.0 * far * near / ((far + near) - zn * (far - near))
    z[window_depth >= 1.0] = np.nan
    return z.astype(np.float32)


def mesh_texture(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB: the mesh's colour texture (row 0 the top, uv v = 1), or None."""
    visual = mesh.visual
    if getattr(visual, "kind", None) != "texture" or getattr(visual, "uv", None) is None:
        return None
    material = getattr(visual, "material", None)
    image = getattr(material, "baseColorTexture", None)
    if image is None:
        image = getattr(material, "image", None)
    if image is None:
        return None
    return np.asarray(image.convert("RGB"), np.uint8)


def mesh_corner_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(F * 3, 3) float RGB in [0, 1] at each face's corners, in ``faces.reshape(-1)`` order, from
    the mesh's vertex or face colours; None where it carries neither."""
    kind = getattr(mesh.visual, "kind", None)
    if kind == "vertex":
        return np.asarray(mesh.visual.vertex_colors, float)[mesh.faces.reshape(-1), :3] / 255.0
    if kind == "face":
        return np.repeat(np.asarray(mesh.visual.face_colors, float)[:, :3] / 255.0, 3, axis=0)
    return None
