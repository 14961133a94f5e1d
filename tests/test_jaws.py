"""The jaw model fit (appliance/jaws.py) against the simulator's truth."""
import numpy as np
import pytest

from appliance.reconstruct.jaws import fit_jaws, tips
from appliance.sim.oracle import OracleDetector
from appliance.reconstruct.reconstructor import Reconstructor
from appliance.render.meshes import JAW_LENGTH_MM
from appliance.sim.motion import PORTS, BeanDrop
from appliance.geometry.triangulate import project


def _jaw_error(k, gt):
    """Mean 3D distance of the two tips, in the better of the two orders."""
    return min(np.linalg.norm(k[[0, 1]] - gt[[0, 1]], axis=1).mean(),
               np.linalg.norm(k[[1, 0]] - gt[[0, 1]], axis=1).mean())


@pytest.fixture(scope="module")
def frames(sim5):
    clip = BeanDrop(seed=5)
    out = [sim5.render(clip.scene(t)) for t in np.linspace(1.2, 6.0, 10)]
    return [fs for fs in out if ((fs.truth.visibility[:, 0] == 2).sum(axis=1) >= 3).sum() >= 2]


def test_tips_are_the_model_geometry():
    wrist, axis = np.array([1.0, 2, 3]), np.array([0, 0.6, -0.8])
    X = tips(wrist, axis, 16.0, np.array([0.3]), np.radians([20.0]))[0]
    assert np.linalg.norm(X - wrist, axis=1) == pytest.approx([16.0, 16.0])
    a, b = X - wrist
    assert np.degrees(np.arccos(a @ b / 256)) == pytest.approx(40.0)
    assert (a + b) / np.linalg.norm(a + b) == pytest.approx(axis)     # symmetric about the axis


def test_fit_recovers_roll_and_opening_from_noise_free_views(rig5):
    P = rig5.P
    wrist, axis = np.array([5.0, -10, 40]), np.array([0.3, 0.2, -0.93])
    axis /= np.linalg.norm(axis)
    for opening, roll in ((7.0, 0.4), (30.0, 2.0), (48.0, 2.9)):
        X = tips(wrist, axis, 16.0, np.array([roll]), np.radians([opening / 2]))[0]
        uv = project(P, X)                       # (V, 2, 2)
        uv[1] = uv[1][[1, 0]]                    # the detector does not order the tips
        fit = fit_jaws(P, uv, np.ones(len(P)), wrist, axis, 16.0)
        assert fit.opening_deg == pytest.approx(opening, abs=0.2)
        assert _jaw_error(fit.tips_mm, X) < 0.05
        assert fit.swap[1] != fit.swap[0]


def test_fit_needs_two_views_and_a_known_axis(rig5):
    P = rig5.P
    uv = np.full((len(P), 2, 2), np.nan)
    uv[0] = [[300, 200], [310, 205]]
    assert fit_jaws(P, uv, np.ones(len(P)), np.zeros(3), np.array([0, 0, -1.0]), 16.0) is None
    uv[1] = [[320, 200], [330, 205]]
    assert fit_jaws(P, uv, np.ones(len(P)), np.zeros(3), np.full(3, np.nan), 16.0) is None
    assert fit_jaws(P, uv, np.array([1.0, 0, 0, 0, 0]), np.zeros(3), np.array([0, 0, -1.0]), 16.0) is None


def test_jaw_model_beats_per_tip_triangulation_with_noisy_tips(sim5, frames):
    """The detector's jaw tips are worse than its wrists: 1 px of noise on every keypoint and
    4 px more on the tips, with one view's tip 47 px off. Through the trocar ports (as the
    shipped configs reconstruct), the model's tips and opening are nearer the truth than
    the tips triangulated one by one."""
    ports = list(PORTS.values())
    free = Reconstructor(sim5.rig, ports=ports)
    model = Reconstructor(sim5.rig, ports=ports, jaw_length_mm=JAW_LENGTH_MM)
    e_free, e_model, a_free, a_model = [], [], [], []
    for i, fs in enumerate(frames):
        dets = OracleDetector(noise_px=1.0, seed=i).detect_truth(fs.truth)
        rng = np.random.default_rng(i)
        tools = [d for view in dets for d in view if d.cls == 0]
        for d in tools:
            d.keypoints[:2] += rng.normal(0, 4.0, (2, 2))
        tools[0].keypoints[0] += (40.0, -25.0)
        gt = fs.truth.keypoints_3d[0]
        for rec, e, a in ((free, e_free, a_free), (model, e_model, a_model)):
            t = next(t for t in rec(dets).tools if np.linalg.norm(t.keypoints_mm[2] - gt[2]) < 10)
            e.append(_jaw_error(t.keypoints_mm, gt))
            a.append(abs(t.jaw_angle_deg - fs.truth.opening_deg[0]))
    assert len(e_model) >= 5
    assert np.median(e_model) < 1.2
    assert np.median(e_model) < 0.6 * np.median(e_free)
    assert np.median(a_model) < 5.0
    assert np.median(a_model) < np.median(a_free)
