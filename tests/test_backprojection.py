"""The back-projection overlay (Fig. 6) through each camera's lens, on a real EGL context: the
tool lands where the camera's own distortion model puts it, not where a pinhole would."""
import numpy as np
import pytest

from appliance.config import Render as RenderConfig
from appliance.geometry.rig import Camera
from appliance.geometry.viewpoint import intrinsics, look_at
from appliance.reconstruct.reconstructor import BeanEstimate, Reconstruction, ToolEstimate
from appliance.render.lens import LensWarp
from appliance.render.novel import NovelViews, scene_from_reconstruction
from appliance.render.renderer import ID_BEAN0

SIZE = (640, 480)


def _camera(dist) -> Camera:
    R, t = look_at((-40.0, -90.0, 95.0), (0.0, 10.0, 0.0))
    return Camera("cam", SIZE, intrinsics(*SIZE, 80.0), np.asarray(dist, float), R, t)


def _rec(wrist) -> Reconstruction:
    """A tool with its wrist at ``wrist`` (mm), shaft up and back towards a port."""
    w = np.asarray(wrist, float)
    u = w - np.array([105.0, -70.0, 160.0])
    u /= np.linalg.norm(u)
    side = np.cross(u, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    k = np.array([w + 15 * u + 3 * side, w + 15 * u - 3 * side, w, w - 30 * u])
    tool = ToolEstimate(k, np.ones((4, 1), bool), np.zeros(4), u, 22.0, np.zeros((1, 4, 2)))
    return Reconstruction((tool,), (), 0.5, 1)


def _corner_tool(dist):
    """The camera with lens ``dist``, its pinhole twin, and a tool whose jaws lie near the
    image's corner, where distortion is largest."""
    cam, pin = _camera(dist), _camera(np.zeros(5))
    wrist = pin.center + pin.ray(np.array([[560.0, 410.0]]))[0] * 110.0
    return cam, pin, _rec(wrist)


def _blob_centroid(mask: np.ndarray, near: np.ndarray, radius: float = 20.0) -> np.ndarray:
    """(2,) centroid of ``mask``'s pixels within ``radius`` px of ``near`` (2,)."""
    ys, xs = np.nonzero(mask)
    close = np.hypot(xs - near[0], ys - near[1]) < radius
    assert close.sum() >= 20, "the bean is drawn near where the lens model puts it"
    return np.array([xs[close].mean(), ys[close].mean()])


@pytest.fixture(scope="module")
def views(gl_ctx):
    return NovelViews(RenderConfig(), ctx=gl_ctx)


@pytest.mark.parametrize("dist", [(-0.32, 0.12, 0.001, -0.0015, -0.02), (0.18, -0.05, 0.0, 0.0, 0.0)])
def test_a_bean_lands_where_the_lens_model_puts_it(views, dist):
    """Barrel and pincushion: drawn through the lens, a bean near the image's corner is centred
    within 1 px of its centre's projection through the camera's distortion model, which lies
    15 px and more from its pinhole projection there."""
    cam, pin = _camera(dist), _camera(np.zeros(5))
    for px in ([560.0, 400.0], [90.0, 80.0], [330.0, 250.0]):
        centre = pin.center + pin.ray(np.array([px]))[0] * 110.0
        rec = Reconstruction((), (BeanEstimate(centre, np.ones(1, bool), 0.5),), 0.5, 1)
        want = cam.project(centre[None])[0]
        lens = LensWarp(cam)
        view = views._renderer(*lens.canvas.size).render(scene_from_reconstruction(rec), lens.canvas,
                                                         views.look, draw_box=False)
        _, ids = lens.apply(view.image, view.ids)
        assert ids.shape == (SIZE[1], SIZE[0])
        got = _blob_centroid(ids == ID_BEAN0, want)
        assert np.linalg.norm(got - want) < 1.0
        if px[0] != 330.0:    # off-centre, the lens moves it far
            assert np.linalg.norm(want - pin.project(centre[None])[0]) > 15


def test_the_overlay_is_drawn_through_the_lens(views):
    """backproject blends exactly the lens-warped tool pixels over the camera's image."""
    cam, pin, rec = _corner_tool((-0.32, 0.12, 0.001, -0.0015, -0.02))
    img = np.full((SIZE[1], SIZE[0], 3), 40, np.uint8)
    (name, out), = views.backproject(rec, [cam], [img], alpha=0.6)
    lens = LensWarp(cam)
    view = views._renderer(*lens.canvas.size).render(scene_from_reconstruction(rec), lens.canvas, views.look,
                                                     draw_box=False)
    _, ids = lens.apply(view.image, view.ids)
    changed = np.any(out != img, axis=2)
    assert name == "cam" and changed.sum() > 200
    assert np.array_equal(changed, ids > 0)
    pinhole = views._renderer(*SIZE).render(scene_from_reconstruction(rec), pin, views.look, draw_box=False)
    assert (changed != (pinhole.ids > 0)).sum() > 0.3 * changed.sum()


def test_a_pinhole_camera_is_drawn_as_before(views):
    """No distortion: the canvas is the camera itself and the warp is the identity."""
    cam = _camera(np.zeros(5))
    lens = LensWarp(cam)
    assert lens.canvas is cam
    rec = _rec((0.0, 10.0, 30.0))
    img = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    (_, out), = views.backproject(rec, [cam], [img], alpha=1.0)
    view = views._renderer(*SIZE).render(scene_from_reconstruction(rec), cam, views.look, draw_box=False)
    assert np.array_equal(out, np.where((view.ids > 0)[..., None], view.image, img))


def test_a_barrel_lens_renders_on_a_larger_canvas():
    """Barrel distortion brings rays from outside the pinhole's frame into the corners: the
    canvas holds them, and each pixel's map lands on the ideal pixel the lens model gives."""
    cam = _camera((-0.32, 0.12, 0.001, -0.0015, -0.02))
    lens = LensWarp(cam)
    w, h = lens.canvas.size
    assert w > SIZE[0] and h > SIZE[1]
    mx, my = lens._maps
    uv = np.array([[5.0, 7.0], [320.0, 240.0], [630.0, 470.0]])
    ideal = cam.undistort(uv)
    shift = np.array([cam.K[0, 2] - lens.canvas.K[0, 2], cam.K[1, 2] - lens.canvas.K[1, 2]])
    for (u, v), p in zip(uv.astype(int), ideal):
        assert np.allclose([mx[v, u], my[v, u]], p - shift, atol=1e-3)
