"""The simulator's camera effects: each knob does what it says, and the truth does not change."""
from __future__ import annotations

import numpy as np
import pytest

from appliance.render.renderer import ID_BOX
from appliance.sim import Simulator
from appliance.sim.effects import UNSEEN_EFFECTS, UNSEEN_LOOK, CameraEffects, random_effects
from appliance.sim.motion import motion


@pytest.fixture(scope="module")
def view(sim5):
    return sim5.render(motion(1, 0, False).scene(2.0)).views[0]


def _apply(fx, view, seed=0):
    return fx.apply(view.image, view.ids, np.random.default_rng(seed)).astype(float)


def test_no_effect_is_the_image_itself(view):
    assert np.array_equal(_apply(CameraEffects(), view), view.image)


def test_light_colour_scales_each_channel(view):
    out = _apply(CameraEffects(light_color=(1.0, 0.5, 0.25)), view)
    img = view.image.astype(float)
    np.testing.assert_allclose(out[..., 2], img[..., 2], atol=1)         # red (BGR)
    np.testing.assert_allclose(out[..., 1], np.floor(img[..., 1] * 0.5), atol=1)
    np.testing.assert_allclose(out[..., 0], np.floor(img[..., 0] * 0.25), atol=1)


def test_vignette_darkens_the_corners_not_the_centre(view):
    out, img = _apply(CameraEffects(vignette=0.5), view), view.image.astype(float)
    h, w = img.shape[:2]
    assert abs(out[h // 2, w // 2] - img[h // 2, w // 2]).max() <= 1
    corner = img[:8, :8].mean()
    assert out[:8, :8].mean() == pytest.approx(corner * 0.5, rel=0.08)


def test_noise_blur_and_jpeg_change_the_pixels_reproducibly(view):
    img = view.image.astype(float)
    noisy = _apply(CameraEffects(noise=5.0), view)
    assert 3.5 < (noisy - img).std() < 5.5
    assert np.array_equal(noisy, _apply(CameraEffects(noise=5.0), view))
    blurred = _apply(CameraEffects(blur_px=5, blur_deg=0), view)
    assert np.abs(np.diff(blurred, axis=1)).mean() < np.abs(np.diff(img, axis=1)).mean()
    jpeg = _apply(CameraEffects(jpeg_quality=30), view)
    assert 0 < np.abs(jpeg - img).mean() < 6


def test_box_texture_paints_only_the_box(view):
    out = _apply(CameraEffects(box_texture=5, box_seed=3, box_strength=1.0), view)
    box = view.ids == ID_BOX
    changed = np.abs(out - view.image).max(axis=2) > 0
    assert changed[box].mean() > 0.5 and not changed[~box].any()


def test_random_effects_are_valid_and_vary():
    rng = np.random.default_rng(0)
    fx = [random_effects(rng) for _ in range(20)]
    assert len({f.light_color for f in fx}) == 20
    assert all(0 <= f.vignette <= 0.6 and f.noise <= 6 and max(f.light_color) <= 1.15 + 1e-9 for f in fx)


def test_an_unseen_box_has_the_same_truth(rig5, gl_ctx):
    from appliance.sim import Renderer

    scene = motion(1, 0, False).scene(2.0)
    plain = Simulator(rig5, Renderer(640, 480, ctx=gl_ctx)).render(scene)
    unseen = Simulator(rig5, Renderer(640, 480, ctx=gl_ctx), effects=UNSEEN_EFFECTS).render(scene, UNSEEN_LOOK)
    np.testing.assert_array_equal(plain.truth.keypoints_2d, unseen.truth.keypoints_2d)
    np.testing.assert_array_equal(plain.truth.visibility, unseen.truth.visibility)
    assert np.abs(plain.views[0].image.astype(int) - unseen.views[0].image).mean() > 20
