"""A background mesh on a real EGL context: drawn with its texture or vertex colours as
photographed (not lit again), grey and lit without; load_background; the depth read back;
the daemon's views and the watched file taking a new background without a restart."""
import os
import time

import numpy as np
import pytest
import trimesh
from PIL import Image

from appliance.config import Render as RenderConfig
from appliance.config import Viewpoint
from appliance.errors import RenderError
from appliance.geometry.rig import Camera
from appliance.geometry.viewpoint import intrinsics, look_at
from appliance.reconstruct.reconstructor import Reconstruction
from appliance.render.background_file import BackgroundFile
from appliance.render.novel import NovelViews, load_background
from appliance.render.renderer import Renderer
from appliance.render.scene import Look, Scene

W, H = 160, 120


def _camera() -> Camera:
    """Looking straight down at the floor from 100 mm."""
    R, t = look_at((0.0, 0.0, 100.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    return Camera("top", (W, H), intrinsics(W, H, 60.0), np.zeros(5), R, t)


def _quad(visual=None) -> trimesh.Trimesh:
    """A 200 mm square at z = 0, wider than the camera's view."""
    v = np.array([(-100, -100, 0), (100, -100, 0), (100, 100, 0), (-100, 100, 0)], float)
    return trimesh.Trimesh(v, np.array([(0, 1, 2), (0, 2, 3)]), visual=visual, process=False)


def _textured() -> trimesh.Trimesh:
    tex = np.zeros((64, 64, 3), np.uint8)       # four solid quarters
    tex[:32, :32], tex[:32, 32:], tex[32:, :32], tex[32:, 32:] = (200, 30, 30), (30, 200, 30), (30, 30, 200), (220, 220, 40)
    uv = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], float)
    return _quad(trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex)))


def _draw(ctx, mesh, look=Look()):
    r = Renderer(W, H, ctx=ctx, background=mesh)
    view = r.render(Scene((), ()), _camera(), look, depth=True)
    r.release()
    return view


def test_a_texture_is_drawn_as_photographed(gl_ctx):
    """The quad's four texels are its four quarters, in RGB as stored (BGR out), exact; and a
    brighter light does not change them."""
    view = _draw(gl_ctx, _textured())
    # the camera's image x runs along world +x, its y along world -y (up = +y at the top)
    assert np.abs(view.image[H // 4, W // 4].astype(int) - (200, 30, 30)[::-1]).max() <= 2   # top left: tex row 0
    assert np.abs(view.image[H // 4, 3 * W // 4].astype(int) - (30, 200, 30)[::-1]).max() <= 2
    assert np.abs(view.image[3 * H // 4, W // 4].astype(int) - (30, 30, 200)[::-1]).max() <= 2
    bright = _draw(gl_ctx, _textured(), Look(light_intensity=1.6, ambient=0.6))
    assert np.array_equal(bright.image, view.image)
    assert (view.ids == 1).all()


def test_vertex_colours_are_drawn_as_photographed(gl_ctx):
    mesh = _quad()
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([[40, 120, 210, 255]], (4, 1)))
    view = _draw(gl_ctx, mesh)
    assert np.abs(view.image.reshape(-1, 3).astype(int) - (210, 120, 40)).max() <= 1


def test_a_mesh_without_colours_is_grey_and_lit(gl_ctx):
    dim = _draw(gl_ctx, _quad(), Look(light_intensity=0.5, ambient=0.1)).image.astype(int)
    bright = _draw(gl_ctx, _quad(), Look(light_intensity=1.0, ambient=0.1)).image.astype(int)
    assert (bright.mean() - dim.mean()) > 20
    assert np.abs(dim[..., 0] - dim[..., 2]).max() <= 1          # grey


def test_the_depth_read_back_is_the_distance_along_the_axis(gl_ctx):
    """The floor 100 mm below a camera looking straight down: 100 mm at every pixel."""
    view = _draw(gl_ctx, _quad())
    assert np.abs(view.depth - 100.0).max() < 0.01
    empty = Renderer(W, H, ctx=gl_ctx).render(Scene((), (), cups_mm=()), Camera(
        "up", (W, H), intrinsics(W, H, 60.0), np.zeros(5), *look_at((0, 0, 50.0), (0, 0, 200.0), (0, 1.0, 0))),
        draw_box=False, depth=True)
    assert np.isnan(empty.depth).all()


def test_load_background(tmp_path):
    assert load_background("sim", lambda p: p) is None
    path = tmp_path / "box.glb"
    path.write_bytes(_textured().export(file_type="glb"))
    mesh = load_background("box.glb", lambda p: tmp_path / p)
    assert len(mesh.faces) == 2 and mesh.visual.kind == "texture"
    ply = tmp_path / "box.ply"
    q = _quad()
    q.visual = trimesh.visual.ColorVisuals(q, vertex_colors=np.tile([[1, 2, 3, 255]], (4, 1)))
    ply.write_bytes(q.export(file_type="ply"))
    assert load_background(str(ply), lambda p: p).visual.kind == "vertex"
    with pytest.raises(RenderError, match="missing.glb"):
        load_background(str(tmp_path / "missing.glb"), lambda p: p)
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"not a mesh")
    with pytest.raises(RenderError, match="bad.glb"):
        load_background(str(bad), lambda p: p)


def test_the_views_take_a_new_background(gl_ctx):
    """set_background: the box layer cached per viewpoint is drawn again with the new mesh,
    the same pixels as views made with it from the start."""
    vp = Viewpoint(name="top", eye=(0.0, 0.0, 100.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                   fov_deg=60.0, width=W, height=H)
    cfg = RenderConfig(viewpoints=[vp])
    rec = Reconstruction((), (), float("nan"), 0)
    views = NovelViews(cfg, ctx=gl_ctx)
    before = views.render(rec)[0][1]
    views.set_background(_textured())
    after = views.render(rec)[0][1]
    fresh = NovelViews(cfg, background=_textured(), ctx=gl_ctx).render(rec)[0][1]
    assert np.array_equal(after, fresh)
    assert np.abs(after.astype(int) - before.astype(int)).mean() > 20


def _wait(watch: BackgroundFile, timeout_s: float = 10.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        mesh = watch.poll()
        if mesh is not None:
            return mesh
        time.sleep(0.01)
    return None


def test_a_rewritten_file_is_picked_up(tmp_path):
    """A new version (modification time and size) is loaded once it has held for one look; a
    file that does not load is reported and the old background stays."""
    path = tmp_path / "box.glb"
    path.write_bytes(_quad().export(file_type="glb"))
    watch = BackgroundFile(str(path), lambda p: p, poll_s=0.0)
    assert _wait(watch, 0.3) is None                   # nothing changed
    path.write_bytes(_textured().export(file_type="glb"))
    os.utime(path, ns=(time.time_ns(), time.time_ns() + 10**9))
    mesh = _wait(watch)
    assert mesh is not None and mesh.visual.kind == "texture" and watch.reloads == 1
    path.write_bytes(b"half a file")
    os.utime(path, ns=(time.time_ns(), time.time_ns() + 2 * 10**9))
    assert _wait(watch, 1.0) is None
    assert watch.errors and "box.glb" in watch.errors[-1] and watch.reloads == 1
    assert BackgroundFile("sim", lambda p: p, poll_s=0.0).poll() is None
