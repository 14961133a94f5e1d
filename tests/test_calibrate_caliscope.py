"""appliance.tools.calibrate on caliscope's real four-camera ChArUco recording, compared
with caliscope's own result (skipped where ../shared/data is absent).

caliscope's intrinsics came from separate intrinsic recordings that are not in the
folder; "from scratch" here has only the 57 extrinsic frame sets, whose corners
cover 15-29% of each image, so its bound is looser than with the given intrinsics.
"""
from __future__ import annotations

import csv

import numpy as np
import pytest

from appliance.tools.calibrate import BoardDetector, calibrate, collect, load_board, open_source
from appliance.geometry.rig import load_rig

ORIGIN_SYNC = 80        # caliscope's capture_volume.toml


def rigid_fit(A: np.ndarray, B: np.ndarray):
    """The rotation + translation f minimising |f(A) - B| (Kabsch). A, B: (N, 3)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    R = Vt.T @ np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
    return lambda X: (X - ca) @ R.T + cb


@pytest.fixture(scope="module")
def recording(caliscope_dir):
    board = load_board(caliscope_dir / "charuco.toml")
    det = BoardDetector(board)
    src = open_source(caliscope_dir)          # finds calibration/extrinsic
    obs = collect(src.sets(), det, src.names)
    xyz = {}
    with open(caliscope_dir / "calibration" / "extrinsic" / "CHARUCO" / "xyz_CHARUCO.csv") as fh:
        for row in csv.DictReader(fh):
            xyz[int(row["sync_index"]), int(row["keypoint_id"])] = \
                np.array([float(row[k]) for k in ("x_coord", "y_coord", "z_coord")]) * 1000.0
    return det, obs, load_rig(caliscope_dir / "config.toml"), xyz


def compare(result, obs, theirs, xyz) -> dict:
    """Camera centres after a rigid fit of our centres onto theirs; our triangulated corners
    against caliscope's xyz_CHARUCO.csv after a rigid fit of the corners."""
    ours = result.rig.centers
    centres = np.linalg.norm(rigid_fit(ours, theirs.centers)(ours) - theirs.centers, axis=1)
    uv = np.where(np.isfinite(result.extrinsics.residuals)[..., None], obs.uv, np.nan)
    V, F, M, _ = uv.shape
    X = result.rig.triangulate(uv.reshape(V, F * M, 2)).reshape(F, M, 3)
    pairs = [(X[f, m], xyz[s, m]) for f, s in enumerate(obs.sync) for m in range(M)
             if (s, m) in xyz and np.isfinite(X[f, m, 0])]
    P, Q = (np.array(a) for a in zip(*pairs))
    fit = rigid_fit(P, Q)
    corners = np.linalg.norm(fit(P) - Q, axis=1)
    centres_by_corners = np.linalg.norm(fit(ours) - theirs.centers, axis=1)
    print(f"\ncamera centres vs caliscope (mm, rigid fit of centres): {np.round(centres, 1)}; "
          f"(rigid fit of {len(P)} corners): {np.round(centres_by_corners, 1)}; corners vs "
          f"xyz_CHARUCO median {np.median(corners):.2f} mm, 95% {np.percentile(corners, 95):.2f} mm\n"
          + result.report.text())
    return dict(centres=centres, centres_by_corners=centres_by_corners, corners=corners)


def test_board_is_found_only_inverted_and_legacy_does_not_matter(recording, caliscope_dir):
    det, obs, _, _ = recording
    assert obs.counts().sum() > 2000 and all(obs.counts().sum(1) > 400)
    board = det.board
    src = open_source(caliscope_dir)
    images = [im for _, ims in src.sets(every=10) for im in ims]
    found = {}
    for inverted in (True, False):
        for legacy in (True, False):
            d = BoardDetector(board.model_copy(update=dict(inverted=inverted, legacy_pattern=legacy)))
            found[inverted, legacy] = sum(len(d.detect(im).ids) for im in images)
    # 5 rows is odd: OpenCV's old and new layouts agree; the print is white-on-black
    assert found[True, True] == found[True, False] > 200
    assert found[False, True] == found[False, False] == 0


def test_extrinsics_with_caliscopes_intrinsics_match_caliscope(recording):
    det, obs, theirs, xyz = recording
    result = calibrate(obs, det, given=theirs, origin_sync=ORIGIN_SYNC)
    m = compare(result, obs, theirs, xyz)
    assert m["centres"].max() < 10.0                 # target: within 1 cm
    assert np.median(m["corners"]) < 2.0
    rep = result.report
    assert abs(rep.edge_mean_mm / 54.0 - 1) < 0.01 and abs(rep.edge_median_mm / 54.0 - 1) < 0.01
    assert all(c.rms_px < 2.0 for c in rep.cameras)


def test_calibration_from_scratch_is_close_to_caliscope(recording):
    det, obs, theirs, xyz = recording
    result = calibrate(obs, det, origin_sync=ORIGIN_SYNC)
    m = compare(result, obs, theirs, xyz)
    assert m["centres"].max() < 15.0                 # measured 10 mm: see the module docstring
    assert np.median(m["corners"]) < 2.5
    rep = result.report
    assert abs(rep.edge_mean_mm / 54.0 - 1) < 0.01 and abs(rep.edge_median_mm / 54.0 - 1) < 0.01
    for c, t in zip(result.rig.cameras, theirs.cameras):
        assert abs(c.K[0, 0] / t.K[0, 0] - 1) < 0.05
