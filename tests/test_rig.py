"""Rig files: our TOML round-trip, caliscope and anipose import, and bad calibrations."""
import csv

import numpy as np
import pytest

from appliance.errors import CalibrationError
from appliance.geometry.rig import Camera, Rig, load_rig, save_rig

K = [[500, 0, 320], [0, 500, 240], [0, 0, 1]]


def test_round_trip_is_exact(rig5, tmp_path):
    path = tmp_path / "rig.toml"
    save_rig(rig5, path)
    back = load_rig(path)
    assert back.names == rig5.names
    for a, b in zip(rig5.cameras, back.cameras):
        for k in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=1e-9, atol=1e-9)


def test_projection_with_distortion_matches_opencv_and_undistorts_back():
    import cv2

    rng = np.random.default_rng(0)
    dist = [-0.33, 0.046, -0.0043, 0.0041, 0.067]
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    cam = Camera("c", (1280, 720), [[903.5, 0, 618.3], [0, 907.9, 394.2], [0, 0, 1]], dist, R, [10, -5, 900])
    X = rng.uniform(-300, 300, (200, 3))
    ours = cam.project(X)
    ref = cv2.projectPoints(X, cv2.Rodrigues(R)[0], cam.t, cam.K, cam.dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    ideal = Camera("i", (1280, 720), cam.K, np.zeros(5), R, cam.t).project(X)
    np.testing.assert_allclose(cam.undistort(ours), ideal, atol=1e-3)


def test_caliscope_import_reprojects_its_own_corners(caliscope_dir):
    rig = load_rig(caliscope_dir / "config.toml")
    assert rig.names == ["cam_0", "cam_1", "cam_2", "cam_3"]
    # caliscope stores metres; the rig is in mm
    assert 500 < np.linalg.norm(rig["cam_0"].t) < 2000
    same = load_rig(caliscope_dir / "camera_array.toml")
    np.testing.assert_allclose(same["cam_2"].R, rig["cam_2"].R)
    base = caliscope_dir / "calibration" / "extrinsic" / "CHARUCO"
    xyz = {}
    with open(base / "xyz_CHARUCO.csv") as f:
        for r in csv.DictReader(f):
            xyz[(r["sync_index"], r["keypoint_id"])] = [float(r[k]) * 1000 for k in ("x_coord", "y_coord", "z_coord")]
    errs = []
    with open(base / "xy_CHARUCO.csv") as f:
        for r in csv.DictReader(f):
            key = (r["sync_index"], r["keypoint_id"])
            if key in xyz:
                cam = rig[f"cam_{r['cam_id']}"]
                uv = cam.project(np.array([xyz[key]]))[0]
                errs.append(np.hypot(uv[0] - float(r["img_loc_x"]), uv[1] - float(r["img_loc_y"])))
    assert len(errs) > 1000
    assert np.median(errs) < 1.5, np.median(errs)


def test_caliscope_detections_triangulate_to_its_points(caliscope_dir):
    """Our DLT on caliscope's own 2D detections lands on its 3D points."""
    rig = load_rig(caliscope_dir / "config.toml")
    base = caliscope_dir / "calibration" / "extrinsic" / "CHARUCO"
    obs = {}
    with open(base / "xy_CHARUCO.csv") as f:
        for r in csv.DictReader(f):
            obs.setdefault((r["sync_index"], r["keypoint_id"]), {})[int(r["cam_id"])] = (
                float(r["img_loc_x"]), float(r["img_loc_y"]))
    ref = {}
    with open(base / "xyz_CHARUCO.csv") as f:
        for r in csv.DictReader(f):
            ref[(r["sync_index"], r["keypoint_id"])] = [float(r[k]) * 1000 for k in ("x_coord", "y_coord", "z_coord")]
    keys = [k for k in ref if k in obs and len(obs[k]) >= 2]
    uv = np.full((4, len(keys), 2), np.nan)
    for j, k in enumerate(keys):
        for c, p in obs[k].items():
            uv[c, j] = p
    X = rig.triangulate(uv)
    d = np.linalg.norm(X - np.array([ref[k] for k in keys]), axis=1)
    assert np.median(d) < 2.0, np.median(d)  # mm, on a 1 m capture volume


def test_anipose_import(tmp_path):
    (tmp_path / "calibration.toml").write_text(
        '[cam_0]\nname = "A"\nsize = [640, 480]\nmatrix = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]\n'
        'distortions = [0.0, 0.0, 0.0, 0.0, 0.0]\nrotation = [0.0, 0.0, 0.0]\ntranslation = [0.0, 0.0, 500.0]\n'
        '[cam_1]\nname = "B"\nsize = [640, 480]\nmatrix = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]\n'
        'distortions = [0.0, 0.0, 0.0, 0.0, 0.0]\nrotation = [0.0, 0.5, 0.0]\ntranslation = [-200.0, 0.0, 500.0]\n'
        '[metadata]\nadjusted = true\n')
    rig = load_rig(tmp_path / "calibration.toml")
    assert rig.names == ["A", "B"]
    np.testing.assert_allclose(rig["B"].R @ rig["B"].R.T, np.eye(3), atol=1e-12)


def test_not_a_rotation():
    with pytest.raises(CalibrationError, match=r"camera 'c0': R is not a rotation matrix \(R @ R.T != I or det\(R\) = 2.0000\)"):
        Camera("c0", (640, 480), K, [0] * 5, np.diag([1.0, 1.0, 2.0]), [0, 0, 0])
    with pytest.raises(CalibrationError, match=r"det\(R\) = -1.0000"):
        Camera("c0", (640, 480), K, [0] * 5, np.diag([1.0, 1.0, -1.0]), [0, 0, 0])


def test_singular_k():
    with pytest.raises(CalibrationError, match=r"camera 'c1': K is singular or not an intrinsic matrix"):
        Camera("c1", (640, 480), [[0, 0, 320], [0, 500, 240], [0, 0, 1]], [0] * 5, np.eye(3), [0, 0, 0])


def test_bad_rig_files(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text('units = "mm"\n[cameras.a]\nsize = [640, 480]\nK = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n'
                 'dist = [0, 0, 0, 0, 0]\nR = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\nt = [0, 0]\n')
    with pytest.raises(CalibrationError, match=r"rig.toml: camera 'a': t: expected shape \(3,\), got \(2,\)"):
        load_rig(p)
    p.write_text('units = "inch"\n[cameras.a]\n')
    with pytest.raises(CalibrationError, match=r"units: 'inch' not allowed; use \"mm\" or \"m\""):
        load_rig(p)
    p.write_text('units = "mm"\n[cameras.a]\nsize = [640, 480]\nK = 1\ndist = []\nR = 1\nt = 1\nfoo = 2\n')
    with pytest.raises(CalibrationError, match=r"cameras.a: unknown key\(s\) \['foo'\]"):
        load_rig(p)
    with pytest.raises(CalibrationError, match=r"calibration file not found"):
        load_rig(tmp_path / "missing.toml")
    p.write_text("this is = = not toml")
    with pytest.raises(CalibrationError, match=r"not valid TOML"):
        load_rig(p)


def test_duplicate_names(rig5):
    with pytest.raises(CalibrationError, match=r"rig: duplicate camera names"):
        Rig([rig5[0], rig5[0]])


def test_two_views_meet_only_where_their_points_triangulate_to_one(rig5):
    """two_views_meet: a point's projections in two views meet; the same pixels with one view's
    moved 40 px along its image no longer do, nor does one view alone."""
    X = np.array([[10.0, -5.0, 30.0]])
    uv = rig5.project(X)                                  # (V, 1, 2)
    other = np.array([[300.0, 50.0]])                     # a false detection elsewhere in view 0
    assert rig5.two_views_meet([(0, np.vstack([other, uv[0]])), (3, uv[3])], 2.0)
    assert not rig5.two_views_meet([(0, uv[0] + [0.0, 40.0]), (3, uv[3])], 2.0)
    assert not rig5.two_views_meet([(0, uv[0])], 2.0)
