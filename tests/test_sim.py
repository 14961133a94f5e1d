"""The simulated box trainer: rendered pixels agree with the exact ground truth."""
import numpy as np
import pytest

from appliance.errors import RenderError
from appliance.render.gl import create_context
from appliance.sim import OCCLUDED, OUTSIDE, VISIBLE, Grasper, Scene
from appliance.sim.motion import PORTS, BeanDrop
from appliance.render.renderer import ID_TOOL0, PART_TIP


def test_rendered_jaw_tip_is_at_its_keypoint(sim5):
    g = Grasper((5.0, 10.0, 25.0), PORTS["right"], roll_deg=90.0, opening_deg=50.0)
    fs = sim5.render(Scene(graspers=(g,), beans=()))
    checked = 0
    for v in range(len(sim5.rig)):
        k = fs.truth.keypoints_2d[v, 0]
        ys, xs = np.nonzero(fs.views[v].ids == ID_TOOL0 + PART_TIP)
        tips = np.column_stack([xs, ys]).astype(float)
        for a, b in ((0, 1), (1, 0)):
            if fs.truth.visibility[v, 0, a] != VISIBLE:
                continue
            mine = tips[np.linalg.norm(tips - k[a], axis=1) < np.linalg.norm(tips - k[b], axis=1)]
            assert len(mine) >= 3, (v, a)
            # the rounded tip is centred on the keypoint
            assert np.linalg.norm(mine.mean(axis=0) - k[a]) <= 1.0, (v, a, mine.mean(axis=0), k[a])
            checked += 1
    assert checked >= 8


def test_visibility_codes(sim5):
    # wrist far outside every view; a tool under a cup is occluded
    out = Grasper((400.0, 0.0, 30.0), PORTS["right"], opening_deg=20.0)
    fs = sim5.render(Scene(graspers=(out,), beans=()))
    assert (fs.truth.visibility[:, 0, 2] == OUTSIDE).all()
    cup_x, cup_y = Scene((), ()).cups_mm[0]
    hidden = Grasper((cup_x, cup_y, 6.0), (cup_x, cup_y - 40.0, 160.0), opening_deg=10.0)
    fs = sim5.render(Scene(graspers=(hidden,), beans=()))
    assert (fs.truth.visibility[:, 0, 0] == OCCLUDED).sum() >= 3


def test_masks_and_marker(sim5):
    scene = BeanDrop(seed=2, marker=True).scene(2.0)
    fs = sim5.render(scene)
    view = fs.views[0]
    assert view.tool_mask(0).sum() > 200
    assert 0 < view.marker_mask(0).sum() < view.tool_mask(0).sum()
    assert view.bean_mask(0).sum() > 10
    plain = sim5.render(BeanDrop(seed=2, marker=False).scene(2.0)).views[0]
    assert plain.marker_mask().sum() == 0


def test_bean_drop_is_seeded_and_moves(sim5):
    a, b = BeanDrop(seed=3), BeanDrop(seed=3)
    np.testing.assert_array_equal(a.scene(3.3).grasper_keypoints(), b.scene(3.3).grasper_keypoints())
    k = np.stack([a.scene(t).grasper_keypoints()[0, 2] for t in np.arange(0, 5, 0.5)])
    assert np.linalg.norm(np.diff(k, axis=0), axis=1).max() > 5
    assert not np.allclose(BeanDrop(seed=4).scene(1.5).bean_centers(), a.scene(1.5).bean_centers())


def test_tool_enters_from_the_edge(sim5):
    fs = sim5.render(BeanDrop(seed=0).scene(0.0))
    # at the start the wrist is near the port: outside at least one view
    assert (fs.truth.visibility[:, 0, 2] == OUTSIDE).any() or (fs.truth.visibility[:, 0, 3] == OUTSIDE).any()


@pytest.mark.parametrize("lib,package", [("libegl", "libegl1"), ("libgl", "libgl1")])
def test_missing_mesa_names_the_package(lib, package):
    name = {"libegl": "/nonexistent/libEGL.so", "libgl": "/nonexistent/libGL.so"}[lib]
    with pytest.raises(RenderError, match=rf"install the Mesa package with `apt-get install {package}`"):
        create_context(**{lib: name})
