"""Reconstruction from (oracle) detections against the simulator's ground truth."""
import numpy as np
import pytest

from appliance.sim.oracle import OracleDetector
from appliance.reconstruct.reconstructor import Reconstructor
from appliance.sim import Bean, Grasper, Scene
from appliance.sim.motion import PORTS, BeanDrop


def _angle(a, b):
    return np.degrees(np.arccos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.fixture(scope="module")
def frames(sim5):
    clip = BeanDrop(seed=5)
    out = [sim5.render(clip.scene(t)) for t in np.linspace(1.2, 6.0, 8)]
    # keep frame sets where the tool is in at least two views (it leaves them while retreating)
    out = [fs for fs in out if ((fs.truth.visibility[:, 0] == 2).sum(axis=1) >= 2).sum() >= 2]
    assert len(out) >= 6
    return out


def test_noise_free_reconstruction_is_exact(sim5, frames):
    rec = Reconstructor(sim5.rig)
    for fs in frames:
        r = rec(OracleDetector(seed=1).detect_truth(fs.truth))
        assert len(r.tools) == 1
        t, gt = r.tools[0], fs.truth.keypoints_3d[0]
        # jaws are unordered: compare as a set
        jaws = min(np.linalg.norm(t.keypoints_mm[[0, 1]] - gt[[0, 1]], axis=1).max(),
                   np.linalg.norm(t.keypoints_mm[[1, 0]] - gt[[0, 1]], axis=1).max())
        assert jaws < 1e-6
        assert np.linalg.norm(t.keypoints_mm[2] - gt[2]) < 1e-6
        assert _angle(t.shaft_dir, -fs.truth.shaft_axis[0]) < 1e-4
        assert t.shaft_dir @ -fs.truth.shaft_axis[0] > 0  # oriented shaft -> wrist
        assert t.jaw_angle_deg == pytest.approx(fs.truth.opening_deg[0], abs=1e-4)
        assert r.bpe_px < 1e-6
        # every visible bean, once, at its place
        n_visible = ((fs.truth.bean_visibility == 2).sum(axis=0) >= 2).sum()
        assert len(r.beans) == n_visible
        for b in r.beans:
            assert np.linalg.norm(fs.truth.beans_3d - b.position_mm, axis=1).min() < 1e-6


def test_noisy_reconstruction_meets_targets(sim5, frames):
    rec = Reconstructor(sim5.rig)
    err_w, err_dir = [], []
    for i, fs in enumerate(frames):
        r = rec(OracleDetector(noise_px=1.0, seed=i).detect_truth(fs.truth))
        t = r.tools[0]
        err_w.append(np.linalg.norm(t.keypoints_mm[2] - fs.truth.keypoints_3d[0, 2]))
        err_dir.append(_angle(t.shaft_dir, fs.truth.shaft_axis[0]))
        assert 0.3 < r.bpe_px < 2.0
    assert np.median(err_w) < 1.5
    assert np.median(err_dir) < 2.0


def test_two_graspers_and_beans_are_associated_by_geometry(sim5):
    g1 = Grasper((-20.0, 5.0, 20.0), PORTS["left"], 10.0, 40.0)
    g2 = Grasper((25.0, 15.0, 30.0), PORTS["right"], 70.0, 20.0)
    beans = tuple(Bean((x, y, 2.5)) for x, y in ((-30, -10), (0, 0), (10, 25), (30, -5)))
    fs = sim5.render(Scene(graspers=(g1, g2), beans=beans))
    dets = OracleDetector(seed=3).detect_truth(fs.truth)
    rng = np.random.default_rng(0)
    for d in dets:
        rng.shuffle(d)  # order in a view means nothing
    r = Reconstructor(sim5.rig)(dets)
    assert len(r.tools) == 2
    wrists = sorted(t.keypoints_mm[2][0] for t in r.tools)
    assert wrists == pytest.approx([-20.0, 25.0], abs=1e-6)
    assert len(r.beans) == 4


def test_one_view_bad_and_one_view_only(sim5, frames):
    fs = frames[3]
    dets = OracleDetector(seed=4).detect_truth(fs.truth)
    for d in dets[1]:
        d.keypoints[:] += 30.0  # a view that is off
    r = Reconstructor(sim5.rig)(dets)
    assert np.linalg.norm(r.tools[0].keypoints_mm[2] - fs.truth.keypoints_3d[0, 2]) < 1e-3
    assert not r.tools[0].used[2, 1]
    only = [d if v == 0 else [] for v, d in enumerate(dets)]
    r = Reconstructor(sim5.rig)(only)
    assert r.tools == () and r.beans == ()
    assert np.isnan(r.bpe_px)
    r = Reconstructor(sim5.rig)([[] for _ in range(5)])
    assert r.tools == () and r.beans == ()


def test_priors_give_the_same_groups(sim5, frames):
    rec = Reconstructor(sim5.rig)
    fs = frames[2]
    dets = OracleDetector(noise_px=0.5, seed=9).detect_truth(fs.truth)
    plain = rec(dets)
    priors = {0: np.array([t.keypoints_mm[2] for t in plain.tools]) + 1.0,
              1: np.array([b.position_mm for b in plain.beans]) - 1.0}
    fast = rec(dets, priors)
    assert len(fast.tools) == len(plain.tools) and len(fast.beans) == len(plain.beans)
    np.testing.assert_allclose(sorted(b.position_mm[0] for b in fast.beans),
                               sorted(b.position_mm[0] for b in plain.beans), atol=1e-9)
    # a stale prior far from everything does not capture detections
    far = rec(dets, {1: np.array([[500.0, 500.0, 0.0]])})
    assert len(far.beans) == len(plain.beans)


def test_jaw_pairing_with_ten_views_matches_the_exhaustive_search():
    from appliance.sim.rigs import sim_rig

    rig = sim_rig(("left", "right"))
    rng = np.random.default_rng(3)
    fast, full = Reconstructor(rig), Reconstructor(rig)
    full.exhaustive_jaw_views = 99
    right = same = 0
    for _ in range(30):
        wrist = rng.uniform([-30, -30, 5], [30, 30, 30])
        jaws = wrist + rng.normal(0, 1, (2, 3)) * [6, 6, 3] + [0, 0, -4]
        X = np.vstack([jaws, wrist, wrist + [0, 20, 30]])
        truth = rig.project(X) + rng.normal(0, 1.0, (len(rig), 4, 2))
        uv = truth.copy()
        flip = rng.random(len(rig)) < 0.5
        uv[flip, 0], uv[flip, 1] = truth[flip, 1], truth[flip, 0]
        a, b = fast._resolve_jaws(uv), full._resolve_jaws(uv)
        same += np.allclose(a, b)
        swapped = [not np.allclose(a[v, 0], truth[v, 0]) for v in range(len(rig))]
        right += all(swapped) or not any(swapped)
    assert same == 30
    assert right >= 27                 # jaws a few mm apart under 1 px noise: nearly always right


def test_shaft_direction_through_the_configured_port(sim5, frames):
    """With the box's ports given, the shaft runs from the port the tool is in to its wrist:
    several times closer to the truth than eq. 1-2 at 3 px noise; a port list that does not
    hold the tool's port is refused (eq. 1-2 kept)."""
    plain = Reconstructor(sim5.rig)
    ported = Reconstructor(sim5.rig, ports=list(PORTS.values()))
    wrong = Reconstructor(sim5.rig, ports=[(0.0, 150.0, 160.0)])
    e_plain, e_port = [], []
    for i, fs in enumerate(frames):
        dets = OracleDetector(noise_px=3.0, seed=10 + i).detect_truth(fs.truth)
        a, b, c = plain(dets).tools[0], ported(dets).tools[0], wrong(dets).tools[0]
        assert np.array_equal(b.port_mm, np.array(PORTS["right"]))   # BeanDrop's port
        assert np.isnan(a.port_mm).all() and np.isnan(c.port_mm).all()
        assert np.array_equal(c.shaft_dir, a.shaft_dir)
        assert b.shaft_dir @ -fs.truth.shaft_axis[0] > 0.99          # still shaft -> wrist
        e_plain.append(_angle(a.shaft_dir, fs.truth.shaft_axis[0]))
        e_port.append(_angle(b.shaft_dir, fs.truth.shaft_axis[0]))
    assert np.median(e_port) < 1.0
    assert np.median(e_port) < np.median(e_plain) / 2


def test_a_second_box_on_one_tool_is_not_a_second_tool(sim5, frames):
    """The model puts a second, weaker box on one grasper in two views: those leftovers pair
    up into a group of their own whose wrist lands a few mm from the tool's, so they are one
    tool (without the merge: two, a phantom on the display). The better detection of a view
    is kept."""
    import dataclasses

    fs = frames[0]
    dets = OracleDetector(seed=1).detect_truth(fs.truth)
    for v in (3, 4):
        d = dets[v][0]
        dets[v] = dets[v] + [dataclasses.replace(d, score=0.5, keypoints=np.array(d.keypoints, float) + 2.5)]
    rec = Reconstructor(sim5.rig)
    assert len(rec.associate(dets, 0)) == 2
    r = rec(dets)
    assert len(r.tools) == 1 and r.tools[0].used[2].sum() == 5
    assert np.linalg.norm(r.tools[0].keypoints_mm[2] - fs.truth.keypoints_3d[0, 2]) < 0.5
    rec.tool_merge_mm = 0.0
    assert len(rec(dets).tools) == 2


def test_two_handed_clip_two_tracks_that_keep_their_ids(gl_ctx):
    """The two-handed task (sim.graspers = 2) seen by both arrays: with 1 px noise every frame
    set where both graspers are in two views or more gives two tools at their wrists, and each
    keeps its track id from frame set to frame set (association by geometry, not list order).
    A grasper's track starts once its wrist is in three views (Tracker.birth_views); before
    that it is not published."""
    from appliance.sim import Renderer, Simulator
    from appliance.sim.motion import TwoHanded
    from appliance.sim.rigs import sim_rig
    from appliance.reconstruct.track import Tracker

    rig = sim_rig(["left", "right"])
    sim = Simulator(rig, Renderer(640, 480, ctx=gl_ctx))
    task, rec, tracker = TwoHanded(seed=3), Reconstructor(rig, reject_threshold_px=10.0), Tracker()
    ids, both, born = {0: set(), 1: set()}, 0, np.zeros(2, bool)
    for i, t in enumerate(np.arange(3.0, 4.6, 1 / 15)):
        fs = sim.render(task.scene(t))
        truth = fs.truth.keypoints_3d                   # (2, 4, 3): right port's grasper first
        raw = rec(OracleDetector(noise_px=1.0, seed=i).detect_truth(fs.truth), tracker.priors())
        r = tracker.update(raw, t)
        wrist_views = (fs.truth.visibility[:, :, 2] == 2).sum(axis=0)
        born |= wrist_views >= 3
        if (wrist_views < 2).any() or not born.all():
            continue
        both += 1
        assert len(raw.tools) == len(r.tools) == 2, t
        for tool in raw.tools:
            assert np.linalg.norm(truth[:, 2] - tool.keypoints_mm[2], axis=1).min() < 2.0, t
        for tool in r.tools:                            # smoothed: it lags a fast tool by a few mm
            d = np.linalg.norm(truth[:, 2] - tool.keypoints_mm[2], axis=1)
            assert d.min() < 15.0 < d.max(), (t, d)
            ids[int(np.argmin(d))].add(tool.track_id)
    assert both >= 15
    assert len(ids[0]) == len(ids[1]) == 1 and ids[0] != ids[1]


def test_a_tool_whose_shaft_few_views_saw_takes_its_tracks_port(sim5, frames):
    """Only one view has the shaft point: eq. 1-2 cannot run, so the shaft direction comes
    from the port that the tracked tool nearest the wrist points to; a tracked tool too far
    away gives nothing. Two views with wildly wrong shaft points (no port within reach) also
    fall back to the track's port."""
    import dataclasses

    ported = Reconstructor(sim5.rig, ports=list(PORTS.values()))
    for i, fs in enumerate(frames[:4]):
        dets = OracleDetector(noise_px=1.0, seed=30 + i).detect_truth(fs.truth)
        seen = [v for v, ds in enumerate(dets) if any(d.cls == 0 for d in ds)]
        one = [[d if d.cls != 0 or v == seen[0] else
                dataclasses.replace(d, kpt_conf=np.array([1.0, 1.0, 1.0, 0.0])) for d in ds]
               for v, ds in enumerate(dets)]
        alone = ported(one).tools[0]
        assert np.isnan(alone.port_mm).all() and np.isnan(alone.shaft_dir).all()
        wrist = fs.truth.keypoints_3d[0, 2]
        truth_dir = -fs.truth.shaft_axis[0]
        near = {"shaft": np.concatenate([wrist + 3.0, truth_dir + [0.1, 0, 0]])[None]}
        t = ported(one, near).tools[0]
        assert np.array_equal(t.port_mm, np.array(PORTS["right"]))
        assert _angle(t.shaft_dir, truth_dir) < 1.0
        far = {"shaft": np.concatenate([wrist + 100.0, truth_dir])[None]}
        assert np.isnan(ported(one, far).tools[0].port_mm).all()
        # every view's shaft point thrown 150 px sideways: eq. 1-2 lands far from any port
        bad = [[d if d.cls != 0 else dataclasses.replace(
                    d, keypoints=d.keypoints + np.array([[0, 0], [0, 0], [0, 0], [150.0, 150.0]]))
                for d in ds] for ds in dets]
        assert np.isnan(ported(bad).tools[0].port_mm).all()
        assert np.array_equal(ported(bad, near).tools[0].port_mm, np.array(PORTS["right"]))


def test_a_tool_seen_in_two_views_starts_no_track_but_a_tracked_one_goes_on_with_two(sim5, frames):
    """Tracker.birth_views: a grasper no track claims is published only with its wrist in three
    views or more (two rays always nearly meet, so two views cannot check a wrist); once tracked
    it is published from two. birth_views=0 publishes the two-view tool at once."""
    from appliance.reconstruct.track import Tracker

    fs = next(f for f in frames if (f.truth.visibility[:, 0, 2] == 2).sum() >= 3)
    dets = OracleDetector(noise_px=0.5, seed=4).detect_truth(fs.truth)
    seen = [v for v, ds in enumerate(dets) if any(d.cls == 0 for d in ds)]
    two = [ds if v in seen[:2] else [d for d in ds if d.cls != 0] for v, ds in enumerate(dets)]
    rec, tracker = Reconstructor(sim5.rig), Tracker()
    raw = rec(two)
    assert len(raw.tools) == 1 and raw.tools[0].used[2].sum() == 2
    assert tracker.update(raw, 0.0).tools == ()                       # not yet: two views
    born = tracker.update(rec(dets, tracker.priors()), 1 / 15).tools
    assert len(born) == 1 and born[0].used[2].sum() >= 3 and born[0].track_id > 0
    on = tracker.update(rec(two, tracker.priors()), 2 / 15).tools     # tracked: two views do
    assert [t.track_id for t in on] == [born[0].track_id] and not on[0].held
    assert len(Tracker(birth_views=0).update(raw, 0.0).tools) == 1
