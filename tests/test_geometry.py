"""Triangulation (eq. 3-5), view rejection, shaft direction (eq. 1-2) and BPE against
ground truth and against a first-order error prediction."""
import numpy as np
import pytest

from appliance.geometry.bpe import bpe
from appliance.errors import GeometryError
from appliance.sim.rigs import sim_rig
from appliance.geometry.triangulate import dlt, shaft_direction, triangulate_robust


@pytest.fixture(scope="module")
def points(rig5):
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-40, 40, 500), rng.uniform(-20, 40, 500), rng.uniform(0, 60, 500)])
    return X, rig5.project(X)


def test_noise_free_triangulation_is_exact(rig5, points):
    X, uv = points
    assert np.abs(rig5.triangulate(uv) - X).max() < 1e-6


def test_nan_views_are_ignored_and_single_views_give_nan(rig5, points):
    X, uv = points
    uv = uv.copy()
    uv[:3, :100] = np.nan     # 2 views left: still exact
    uv[1:, 100:110] = np.nan  # 1 view left: not solvable
    Xh = rig5.triangulate(uv)
    assert np.abs(Xh[:100] - X[:100]).max() < 1e-6
    assert np.isnan(Xh[100:110]).all()
    assert np.abs(Xh[110:] - X[110:]).max() < 1e-6


def _predicted_rms(rig, X, sigma):
    """First-order prediction: Cov(X) = sigma^2 (J^T J)^-1, J the stacked projection Jacobian."""
    out = []
    for x in X:
        J = []
        for c in rig.cameras:
            Xc = c.R @ x + c.t
            fx, fy = c.K[0, 0], c.K[1, 1]
            d = np.array([[fx / Xc[2], 0, -fx * Xc[0] / Xc[2] ** 2],
                          [0, fy / Xc[2], -fy * Xc[1] / Xc[2] ** 2]])
            J.append(d @ c.R)
        J = np.vstack(J)
        out.append(np.trace(np.linalg.inv(J.T @ J)) * sigma ** 2)
    return np.sqrt(np.mean(out))


def test_noise_matches_first_order_prediction(rig5, points):
    X, uv = points
    sigma, V = 0.5, len(rig5)
    rng = np.random.default_rng(2)
    noisy = uv + rng.normal(0, sigma, uv.shape)
    Xh = rig5.triangulate(noisy)
    rms_3d = np.sqrt(np.mean(np.sum((Xh - X) ** 2, axis=1)))
    predicted = _predicted_rms(rig5, X, sigma)
    assert 0.85 * predicted < rms_3d < 1.15 * predicted, (rms_3d, predicted)
    # residual of a least-squares fit with 3 unknowns from 2V observations
    res = np.sqrt(np.nanmean(np.sum((rig5.project(Xh) - noisy) ** 2, axis=-1)))
    expected = sigma * np.sqrt((2 * V - 3) / V)
    assert 0.93 * expected < res < 1.07 * expected, (res, expected)
    b = bpe(rig5, Xh, noisy)
    assert b.count == V * len(X)
    # mean of a Rayleigh-like distance: between 0.8 and 1.0 of the RMS
    assert 0.8 * expected < b.pd_px < expected
    assert b.ppw == pytest.approx(b.pd_px / 640) and b.pph == pytest.approx(b.pd_px / 480)


def test_corrupted_view_is_rejected(rig5, points):
    X, uv = points
    rng = np.random.default_rng(3)
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    noisy[2] += np.array([25.0, -18.0])  # view 2 is off by 31 px everywhere
    P = rig5.P
    tri = triangulate_robust(P, rig5.undistort(noisy), threshold_px=5.0)
    assert not tri.used[2].any()
    assert tri.used[[0, 1, 3, 4]].all()
    assert np.median(np.linalg.norm(tri.X - X, axis=1)) < 0.5
    plain = dlt(P, rig5.undistort(noisy))
    assert np.median(np.linalg.norm(plain - X, axis=1)) > 2.0


def test_rejection_keeps_two_views(rig5, points):
    X, uv = points
    bad = uv.copy()
    bad[0] += 40.0
    bad[1] -= 40.0
    bad[2:4] = np.nan
    tri = triangulate_robust(rig5.P, bad, threshold_px=2.0, min_views=2)
    assert (tri.used.sum(axis=0)[np.isfinite(tri.X[:, 0])] >= 2).all()


def test_confidence_weights_downweight_a_bad_view(rig5, points):
    X, uv = points
    bad = uv.copy()
    bad[4] += 20.0
    w = np.array([1, 1, 1, 1, 0.01])
    e_w = np.median(np.linalg.norm(rig5.triangulate(bad, w) - X, axis=1))
    e_u = np.median(np.linalg.norm(rig5.triangulate(bad) - X, axis=1))
    assert e_w < 0.05 * e_u


def _shaft_trial(rig, rng, noise_px):
    wrist = np.array([rng.uniform(-30, 30), rng.uniform(-10, 30), rng.uniform(10, 50)])
    u = rng.normal(size=3)
    u[2] = abs(u[2]) + 0.5
    u /= np.linalg.norm(u)
    shaft = wrist + 30 * u
    uv = rig.project(np.stack([wrist, shaft])) + rng.normal(0, noise_px, (len(rig), 2, 2))
    rw = np.stack([c.ray(p[:1])[0] for c, p in zip(rig.cameras, uv)])
    ra = np.stack([c.ray(p[1:])[0] for c, p in zip(rig.cameras, uv)])
    est = shaft_direction(rw, ra)
    return np.degrees(np.arccos(min(1.0, abs(est @ u))))


def test_shaft_direction(rig5):
    rng = np.random.default_rng(4)
    assert max(_shaft_trial(rig5, rng, 0.0) for _ in range(50)) < 0.1
    errs = [_shaft_trial(rig5, rng, 1.0) for _ in range(300)]
    assert np.median(errs) < 2.0


def test_shaft_direction_from_two_views(rig5):
    rig2 = rig5.subset(rig5.names[:2])
    rng = np.random.default_rng(5)
    assert max(_shaft_trial(rig2, rng, 0.0) for _ in range(20)) < 0.1


def test_wrong_shapes_and_view_counts(rig5):
    with pytest.raises(GeometryError, match=r"points: expected shape \(V, N, 2\) = views x points x xy, got \(5, 3, 3\)"):
        rig5.triangulate(np.zeros((5, 3, 3)))
    with pytest.raises(GeometryError, match=r"points: 4 views given but the rig has 5 cameras"):
        rig5.triangulate(np.zeros((4, 3, 2)))
    with pytest.raises(GeometryError, match=r"weights: expected shape \(V,\) or \(V, N\)"):
        rig5.triangulate(np.zeros((5, 3, 2)), np.ones(4))
    with pytest.raises(GeometryError, match=r"3D points: expected shape \(N, 3\), got \(3,\)"):
        rig5.project(np.zeros(3))


def test_ten_view_rig(points):
    rig10 = sim_rig(["left", "right"])
    X, _ = points
    assert np.abs(rig10.triangulate(rig10.project(X)) - X).max() < 1e-6


def test_rejection_drops_each_points_own_bad_views(points):
    """10 views, every point with its own two corrupted views (the batched leave-one-out
    trials must keep each point's choice apart from the others')."""
    rig10 = sim_rig(["left", "right"])
    X, _ = points
    X = X[:60]
    uv = rig10.project(X) + np.random.default_rng(5).normal(0, 0.3, (10, 60, 2))
    bad = np.zeros((10, 60), bool)
    for n in range(60):
        bad[[n % 10, (3 * n + 1) % 10], n] = True
    uv[bad] += np.array([30.0, -22.0])
    tri = triangulate_robust(rig10.P, rig10.undistort(uv), threshold_px=5.0)
    assert np.array_equal(tri.used, ~bad)
    assert np.linalg.norm(tri.X - X, axis=1).max() < 1.0
