"""Background capture (reconstruct/background) against the simulated box's ground truth, on a
real EGL context: the reconstructed floor's depth, the tools masked out, the mesh file."""
import time

import numpy as np
import pytest

from appliance.config.background import Background
from appliance.errors import GeometryError
from appliance.lab import render_quality as rq
from appliance.reconstruct.background import reconstruct_background, save_background
from appliance.reconstruct.background.views import clean_views, tool_mask
from appliance.render.novel import load_background
from appliance.render.renderer import Renderer
from appliance.render.scene import Scene
from appliance.sim.rigs import sim_rig
from appliance.skeleton import BEAN, GRASPER


class _Det:
    def __init__(self, cls, box, keypoints):
        self.cls, self.box, self.keypoints = cls, np.asarray(box, float), np.asarray(keypoints, float)


@pytest.fixture(scope="module")
def small(gl_ctx):
    """The 5-view array at 320x240: its true tool-free views and the capture from all five."""
    rig = sim_rig(["left"], 320, 240)
    renderer = Renderer(320, 240, ctx=gl_ctx)
    truth = rq.true_views(rig, renderer)
    cap = reconstruct_background(rig, [t.image for t in truth], None, Background())
    yield rig, renderer, truth, cap
    renderer.release()


def test_the_floor_is_within_a_millimetre_of_the_truth(small):
    """Rendered from each view, the mesh's depth over the floor that three or more cameras see
    is within 1 mm of the truth by the median (0.1 mm measured at 320x240) and covers it; the
    tenth of it farthest off is where a surface was guessed (under 5 mm)."""
    rig, renderer, truth, cap = small
    renderer.set_background(cap.mesh)
    depths = [t.depth for t in truth]
    for v, cam in enumerate(rig.cameras):
        view = renderer.render(Scene((), ()), cam, depth=True)
        f = rq.floor_error(cam, view.depth, truth[v], rq.seen_by(rig, cam, truth[v].depth, depths))
        assert f["pixels"] > 10000
        assert f["median_mm"] < 1.0 and f["p90_mm"] < 5.0
        assert f["covered"] > 0.95


def test_the_mesh_is_textured_from_the_views(small):
    """Each view sees its own image again where it owns the surface: the capture's colours are
    the photographs' (PSNR over the covered pixels well above what a grey box gives; SSIM 0.88
    at 320x240, where the seams between the views' patches weigh more)."""
    rig, renderer, truth, cap = small
    renderer.set_background(cap.mesh)
    row, _ = rq.score_view(renderer, rig.cameras[2], truth[2].image, np.ones((240, 320), bool))
    assert row["covered"] > 0.9
    assert row["psnr_covered_db"] > 20 and row["ssim_covered"] > 0.85


def test_what_no_two_views_match_is_guessed_behind_what_they_did(small):
    """The walls (one flat grey) match at any depth: left open without background.fill_unmatched,
    given a surface with it, set back so the measured floor stays where it was measured."""
    rig, renderer, truth, cap = small
    open_ = reconstruct_background(rig, [t.image for t in truth], None, Background(fill_unmatched=False))
    walls = (truth[2].ids == 1) & (truth[2].depth > 0)
    cam = rig.cameras[2]
    u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
    X = ((np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T) * truth[2].depth[..., None] - cam.t) @ cam.R
    walls &= X[..., 2] > 5.0                                      # off the floor: the walls
    got = {}
    for name, c in (("open", open_), ("filled", cap)):
        renderer.set_background(c.mesh)
        got[name] = renderer.render(Scene((), ()), cam, depth=True).depth
    assert np.isfinite(got["open"][walls]).mean() < 0.2
    assert np.isfinite(got["filled"][walls]).mean() > 0.9
    floor_open = np.isfinite(got["open"]) & ~walls & (truth[2].ids == 1)
    assert np.median(np.abs(got["filled"] - got["open"])[floor_open]) < 0.05


def test_the_glb_round_trip_keeps_mesh_and_texture(small, tmp_path):
    rig, renderer, truth, cap = small
    path = save_background(cap, tmp_path / "bg.glb")
    mesh = load_background(str(path), lambda p: p)
    assert len(mesh.faces) == len(cap.mesh.faces)
    assert np.allclose(mesh.vertices, cap.mesh.vertices, atol=1e-4)
    assert np.asarray(mesh.visual.material.baseColorTexture).shape == np.asarray(cap.mesh.visual.material.image).shape
    with pytest.raises(GeometryError, match="glb"):
        save_background(cap, tmp_path / "bg.ply")


def test_a_rig_and_its_images_must_match(small):
    rig, _, truth, _ = small
    with pytest.raises(GeometryError, match="one image per camera"):
        reconstruct_background(rig, [t.image for t in truth[:3]], None)
    with pytest.raises(GeometryError, match="320x240"):
        reconstruct_background(rig, [t.image[:100] for t in truth], None)


def test_a_tool_mask_covers_the_head_and_the_shaft_to_the_edge():
    """The detection's box grown by the margin, and a band from the wrist through the shaft
    keypoint on to the image's edge; a bean is not masked."""
    d = _Det(GRASPER, (100, 100, 140, 130), [(110, 125), (130, 125), (120, 105), (150, 75)])
    m = tool_mask([d, _Det(BEAN, (20, 200, 30, 210), np.full((4, 2), 25.0))], (240, 320), 5)
    assert m[98, 98] and m[132, 142] and not m[200, 25]
    axis = np.array([30.0, -30.0]) / np.hypot(30, 30)
    for s in (40, 80, 120):               # along the shaft, out to the top edge
        x, y = (np.array([120.0, 105.0]) + s * axis).astype(int)
        if 0 <= x < 320 and 0 <= y < 240:
            assert m[y, x]
    assert m[0, 225:235].any()            # the band reaches the image's edge
    assert not m[230, 300] and not m[10, 20]
    assert m.mean() < 0.2


def test_the_median_of_the_unmasked_frames_recovers_the_box():
    """A tool moving over a still box: where some frame saw the box, the median of the frames
    that saw it is the box exactly; where every frame had the tool, the mask says unknown."""
    rng = np.random.default_rng(0)
    box = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    frames, masks = [], []
    for k in range(5):
        img = box.copy()
        tool = np.zeros((60, 80), bool)
        tool[10:30, 5 + 12 * k: 25 + 12 * k] = True
        tool[40:50, 30:40] = True          # a spot the tool never leaves
        img[tool] = 255
        frames.append([img, None if k == 2 else img])
        masks.append([~tool, ~tool])
    images, seen = clean_views(frames, masks)
    for im, m in zip(images, seen):
        assert not m[40:50, 30:40].any() and m.mean() > 0.9
        assert np.array_equal(im[m], box[m])


@pytest.mark.slow
def test_five_views_at_full_size_in_under_30_s(gl_ctx):
    """The done-when figures on the simulator at 640x480: capture of 5 views under 30 s, the
    floor within 1 mm by the median; left out of the capture, a view's image is reproduced
    with SSIM >= 0.9 over the background the other four cover."""
    rig = sim_rig(["left"])
    renderer = Renderer(640, 480, ctx=gl_ctx)
    truth = rq.true_views(rig, renderer)
    images = [t.image for t in truth]
    t0 = time.perf_counter()
    cap = reconstruct_background(rig, images, None, Background())
    assert time.perf_counter() - t0 < 30.0
    renderer.set_background(cap.mesh)
    depths = [t.depth for t in truth]
    for v, cam in enumerate(rig.cameras):
        view = renderer.render(Scene((), ()), cam, depth=True)
        f = rq.floor_error(cam, view.depth, truth[v], rq.seen_by(rig, cam, truth[v].depth, depths))
        assert f["median_mm"] < 1.0 and f["covered"] > 0.85
    held = 2
    keep = [n for i, n in enumerate(rig.names) if i != held]
    cap = reconstruct_background(rig.subset(keep), [im for i, im in enumerate(images) if i != held], None)
    renderer.set_background(cap.mesh)
    row, view = rq.score_view(renderer, rig.cameras[held], images[held], np.ones((480, 640), bool))
    assert row["ssim_covered"] >= 0.9 and row["covered"] > 0.9
    seen = rq.seen_by(rig.subset(keep), rig.cameras[held], truth[held].depth, [depths[i] for i in range(5) if i != held])
    assert rq.floor_error(rig.cameras[held], view.depth, truth[held], seen)["median_mm"] < 1.0
    renderer.release()


def test_a_distorted_rig_is_undistorted_first(gl_ctx):
    """Cameras with lens distortion (their images drawn through their lens): the capture works
    on the undistorted images and its floor is as close to the truth as a pinhole rig's."""
    from appliance.geometry.rig import Camera, Rig
    from appliance.render.lens import LensWarp

    pin = sim_rig(["left"], 320, 240)
    rig = Rig(Camera(c.name, c.size, c.K, (-0.12, 0.03, 0.0, 0.0, 0.0), c.R, c.t) for c in pin.cameras)
    images = []
    for cam in rig.cameras:
        lens = LensWarp(cam)
        r = Renderer(*lens.canvas.size, ctx=gl_ctx)
        view = r.render(Scene((), ()), lens.canvas)
        images.append(lens.apply(view.image, view.ids)[0])
        r.release()
    corner = np.array([[4.0, 4.0]])
    assert np.linalg.norm(rig.cameras[0].undistort(corner) - corner) > 8     # the lens moves the corners
    cap = reconstruct_background(rig, images, None, Background())
    renderer = Renderer(320, 240, ctx=gl_ctx, background=cap.mesh)
    truth = rq.true_views(pin, Renderer(320, 240, ctx=gl_ctx))
    depths = [t.depth for t in truth]
    for v, cam in enumerate(cap.cameras):
        assert not cam.dist.any()
        view = renderer.render(Scene((), ()), cam, depth=True)
        f = rq.floor_error(cam, view.depth, truth[v], rq.seen_by(pin, cam, truth[v].depth, depths))
        assert f["median_mm"] < 1.0 and f["covered"] > 0.7
    renderer.release()


@pytest.mark.slow
def test_capture_end_to_end_from_the_fake_array(tmp_path, monkeypatch):
    """`appliance background capture` on the fake array, the tools masked by the oracle: the
    GLB is written and its floor lies within 1 mm of the truth."""
    from appliance.cli import main
    from appliance.config import load_config

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    cfg_path = tmp_path / "box.toml"
    cfg_path.write_text(
        '[source]\ntype = "fake"\n[source.fake]\nfps = 30.0\nclip_frames = 24\n'
        '[sim]\narrays = ["left"]\nwidth = 320\nheight = 240\n'
        '[detector]\ntype = "oracle"\n'
        '[background]\nframes = 3\nspacing_s = 0.2\n'
        '[render]\nbackground = "bg.glb"\n')
    assert main(["background", "capture", "-c", str(cfg_path), "--quiet"]) == 0
    cfg = load_config(cfg_path)
    mesh = load_background(cfg.render.background, cfg.resolve)
    assert len(mesh.faces) > 5000 and (tmp_path / "bg.glb").exists()
    rig = sim_rig(["left"], 320, 240)
    from appliance.render.gl import shared_context

    renderer = Renderer(320, 240, ctx=shared_context(), background=mesh)
    truth = rq.true_views(rig, Renderer(320, 240, ctx=shared_context()))
    cam = rig.cameras[2]
    view = renderer.render(Scene((), ()), cam, depth=True)
    f = rq.floor_error(cam, view.depth, truth[2], rq.seen_by(rig, cam, truth[2].depth, [t.depth for t in truth]))
    assert f["median_mm"] < 1.0 and f["covered"] > 0.6


def test_frame_sets_are_taken_apart_and_in_the_rig_s_order():
    """take_framesets keeps frame sets spacing_s apart by capture time and puts the views in
    the calibration's order, whatever the source's; a camera the source lacks is an error."""
    from drivers.source import Frame, FrameSet

    from appliance.reconstruct.background.views import take_framesets

    class Source:
        def __init__(self):
            self.n = 0

        def read(self, timeout_s=1.0):
            self.n += 1
            ims = [np.full((8, 8, 3), 10 * self.n + k, np.uint8) for k in range(2)]
            t = self.n * 100_000_000                                  # 10 frame sets a second
            return FrameSet(self.n, t, ("b", "a"), tuple(Frame(c, im, t, self.n) for c, im in zip("ba", ims)))

    images, masks = take_framesets(Source(), None, 3, 0.25, 0, cameras=["a", "b"])
    assert [int(ims[0][0, 0, 0]) for ims in images] == [11, 41, 71]   # frame sets 1, 4, 7; view "a" first
    assert [int(ims[1][0, 0, 0]) for ims in images] == [10, 40, 70]
    assert all(m.all() for ms in masks for m in ms)
    with pytest.raises(ValueError, match="'c'"):
        take_framesets(Source(), None, 1, 0.0, 0, cameras=["a", "c"])


def test_a_guess_stays_inside_what_the_view_saw():
    """A guessed depth spreads a plane's inverse depth into the hole, set back by fill_push,
    and never into pixels the view saw only a tool in (their colour is unknown)."""
    from appliance.reconstruct.background.fuse import guess

    depth = np.repeat((1.0 / (1 / 100.0 + (1 / 200.0 - 1 / 100.0) * np.linspace(0, 1, 60)))[:, None], 80, 1)
    depth = depth.astype(np.float32)
    truth = depth.copy()
    depth[20:40, 10:70] = np.nan
    seen = np.ones(depth.shape, bool)
    seen[25:30, 30:40] = False
    out, guessed = guess(depth, 0.03, seen)
    assert guessed.sum() == 20 * 60 - 50 and not guessed[25:30, 30:40].any()
    assert np.isnan(out[25:30, 30:40]).all()
    ratio = out[guessed] / truth[guessed]      # the inverse depth runs linearly down the rows
    assert abs(np.median(ratio) - 1.03) < 0.01 and np.abs(ratio - 1.03).max() < 0.15
    assert np.array_equal(out[~np.isnan(depth)], depth[~np.isnan(depth)])
