"""Novel views (render.py) on a real EGL context: the box drawn once per viewpoint gives the
same pixels as drawing everything every frame; a moved viewpoint redraws it; the tool is
drawn where its 3D pose projects."""
import numpy as np
import pytest

from appliance.config import Render as RenderConfig
from appliance.config import Viewpoint
from appliance.reconstruct.reconstructor import BeanEstimate, Reconstruction, ToolEstimate
from appliance.render.novel import NovelViews, scene_from_reconstruction, viewpoint_camera
from appliance.render.renderer import ID_BEAN0, ID_BOX, ID_CUP, ID_TOOL0


def _rec(wrist=(10.0, 20.0, 40.0), shaft_dir=(0.3, -0.2, -0.93)) -> Reconstruction:
    u = np.array(shaft_dir) / np.linalg.norm(shaft_dir)
    w = np.array(wrist)
    side = np.cross(u, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    jaws = [w + 15 * u + 3 * side, w + 15 * u - 3 * side]
    k = np.array(jaws + [w, w - 30 * u])
    tool = ToolEstimate(k, np.ones((4, 5), bool), np.zeros(4), u, 22.0, np.zeros((5, 4, 2)))
    beans = (BeanEstimate(np.array([-30.0, 10.0, 3.0]), np.ones(5, bool), 0.5),)
    return Reconstruction((tool,), beans, 0.5, 20)


@pytest.fixture(scope="module")
def views(gl_ctx):
    vp = Viewpoint(name="side", eye=(150.0, -170.0, 110.0), target=(0.0, 15.0, 5.0))
    return NovelViews(RenderConfig(viewpoints=[vp]), ctx=gl_ctx)


def _full(views, rec):
    """Every part drawn this frame, no cached box."""
    vp = views.viewpoints[0]
    cam = viewpoint_camera(vp)
    return views._renderer(*cam.size).render(scene_from_reconstruction(rec), cam, views.look)


def test_cached_box_gives_the_same_pixels(views):
    for rec in (_rec(), _rec(wrist=(-20.0, 0.0, 30.0), shaft_dir=(-0.4, 0.1, -0.9))):
        (name, img), = views.render(rec)
        assert name == "side"
        full = _full(views, rec)
        assert np.array_equal(img, full.image)
        assert (full.ids >= ID_TOOL0).sum() > 500   # the tool is in the picture


def test_a_moved_viewpoint_redraws_the_box(views):
    rec = _rec()
    before = views.render(rec)[0][1]
    views.set_viewpoint("side", (-160.0, -150.0, 120.0), (0.0, 10.0, 5.0), 55.0)
    after = views.render(rec)[0][1]
    assert np.array_equal(after, _full(views, rec).image)
    assert np.abs(after.astype(int) - before.astype(int)).mean() > 5.0


def test_the_tool_is_drawn_where_its_wrist_projects(views):
    rec = _rec()
    views.render(rec)
    cam = viewpoint_camera(views.viewpoints[0])
    uv = cam.project(rec.tools[0].keypoints_mm[2][None])[0]
    ids = views._renderer(*cam.size).render(scene_from_reconstruction(rec), cam, views.look,
                                            static=views._static["side"][1]).ids
    x, y = np.round(uv).astype(int)
    patch = ids[y - 4:y + 5, x - 4:x + 5]
    assert ((patch >= ID_TOOL0) & (patch < ID_BEAN0)).any()
    assert (ids == ID_BEAN0).sum() > 10           # the bean too
    assert not np.isin(ids, [ID_BOX, ID_CUP]).any()  # over the cached box only this frame's parts have ids
