"""appliance.tools.calibrate on synthetic board views: the simulator's trocar array is
recovered from rendered ChArUco views; bad input gets a message naming the camera."""
from __future__ import annotations

import argparse
import struct
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest

from appliance.tools.calibrate import BoardDetector, calibrate, collect, load_board, open_source
from appliance.cli.calibrate import register
from appliance.tools.calibrate.extrinsics import FLOOR_FROM_BOARD
from appliance.tools.calibrate.observations import check
from appliance.config.board import Board
from appliance.errors import CalibrationError, ConfigError
from appliance.geometry.rig import load_rig

DPI = 254.0                 # 10 px per mm in the printed image we warp from
MARGIN_MM = 5.0
N_SETS = 100


def rot(axis, deg) -> np.ndarray:
    axis = np.asarray(axis, float)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))[0]


def board_poses(board: Board, n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) T_sim_board: set 0 flat on the floor (z = 0), the rest waved above it."""
    rng = np.random.default_rng(seed)
    face_up = np.diag([1.0, -1.0, -1.0])           # board +z (into the print) points down
    w, h = board.size_mm
    out = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        if k == 0:
            R, c = rot([0, 0, 1], 20) @ face_up, np.array([-5.0, 10.0, 0.0])
        else:
            tilt = rot([*rng.normal(size=2), 0], rng.uniform(0, 40))
            R = tilt @ rot([0, 0, 1], rng.uniform(-180, 180)) @ face_up
            c = np.array([-5 + rng.uniform(-25, 25), 10 + rng.uniform(-25, 25), rng.uniform(0, 40)])
        out[k, :3, :3], out[k, :3, 3] = R, c - R @ np.array([w / 2, h / 2, 0])
    return out


def render(cam, T_sim_board: np.ndarray, printed: np.ndarray, rng, ss: int = 2) -> np.ndarray:
    """The printed board as cam sees it: the exact plane homography, 2x supersampled, mild blur and noise."""
    ppm, margin = DPI / 25.4, round(MARGIN_MM * DPI / 25.4)
    # printed pixel centres -> board mm (pixel i spans [i, i + 1) in the print)
    A = np.array([[1 / ppm, 0, (0.5 - margin) / ppm], [0, 1 / ppm, (0.5 - margin) / ppm], [0, 0, 1]])
    R, t = cam.R @ T_sim_board[:3, :3], cam.R @ T_sim_board[:3, 3] + cam.t
    H = cam.K @ np.column_stack([R[:, 0], R[:, 1], t])
    S = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1]])
    w, h = cam.size
    big = cv2.warpPerspective(printed, S @ H @ A, (w * ss, h * ss), flags=cv2.INTER_LINEAR, borderValue=100)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def frame_sets(rig, board: Board, poses: np.ndarray, seed: int = 1):
    printed = BoardDetector(board).image(DPI, MARGIN_MM)
    rng = np.random.default_rng(seed)
    for k, T in enumerate(poses):
        yield k, [render(c, T, printed, rng) for c in rig.cameras]


def pose_errors(true_rig, T_sim_floor: np.ndarray, rig) -> np.ndarray:
    """(V, 2) camera-centre error (mm) and rotation error (deg) in the floor board's world frame."""
    out = []
    for ct, c in zip(true_rig.cameras, rig.cameras):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = ct.R, ct.t
        T = T @ T_sim_floor @ FLOOR_FROM_BOARD          # T_camera_world
        center = -T[:3, :3].T @ T[:3, 3]
        cos = (np.trace(T[:3, :3].T @ c.R) - 1) / 2
        out.append((np.linalg.norm(center - c.center), np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    return np.array(out)


@pytest.fixture(scope="module")
def synth(rig5):
    board = Board()
    det = BoardDetector(board)
    poses = board_poses(board, N_SETS)
    t0 = time.perf_counter()
    obs = collect(frame_sets(rig5, board, poses), det, tuple(rig5.names))
    return det, poses, obs, time.perf_counter() - t0


def test_board_image_is_true_scale_and_detectable(tmp_path):
    board = Board(columns=5, rows=7, square_mm=12.0, marker_mm=9.0)
    det = BoardDetector(board)
    img = det.image(dpi=300, margin_mm=10)
    px = 300 / 25.4
    assert img.shape == (round(7 * 12 * px) + 2 * round(10 * px), round(5 * 12 * px) + 2 * round(10 * px))
    found = det.detect(img)
    assert sorted(found.ids) == list(range(24))
    # the corners sit where the print's scale says (squares are whole pixels: each within 1 px)
    uv = found.uv[np.argsort(found.ids)]
    np.testing.assert_allclose(np.linalg.norm(np.diff(uv[:4], axis=0), axis=1), 12 * px, atol=1.0)
    assert np.linalg.norm(uv[3] - uv[0]) == pytest.approx(3 * 12 * px, abs=0.5)
    out = tmp_path / "board.png"
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    args = p.parse_args(["calibrate", "board", "--out", str(out), "--dpi", "300"])
    assert args.func(args) == 0
    data = out.read_bytes()
    i = data.index(b"pHYs")
    assert struct.unpack(">IIB", data[i + 4:i + 13]) == (11811, 11811, 1)   # 300 dpi in px/m
    assert cv2.imread(str(out), cv2.IMREAD_GRAYSCALE).shape == img.shape


def test_board_files_ours_and_caliscope(tmp_path):
    ours = tmp_path / "board.toml"
    ours.write_text('[board]\ntype = "charuco"\ncolumns = 4\nrows = 5\nsquare_mm = 54\n'
                    'marker_mm = 40.5\ndictionary = "DICT_4X4_1000"\ninverted = true\n')
    cal = tmp_path / "charuco.toml"
    cal.write_text('columns = 4\nrows = 5\nboard_height = 11.0\nboard_width = 8.5\n'
                   'dictionary = "DICT_4X4_1000"\nunits = "inch"\naruco_scale = 0.75\n'
                   'square_size_override_cm = 5.4\ninverted = true\n')
    assert load_board(ours) == load_board(cal)
    assert load_board(cal).marker_mm == pytest.approx(40.5)
    bad = tmp_path / "bad.toml"
    bad.write_text('columns = 4\nrows = 5\nsquare_mm = 10\nmarker_mm = 12\n')
    with pytest.raises(ConfigError, match="marker_mm"):
        load_board(bad)
    bad.write_text('columns = 4\nrows = 5\ndictionary = "DICT_4X4_999"\n')
    with pytest.raises(ConfigError, match="dictionary"):
        load_board(bad)


def test_recovers_the_sim_rig_from_scratch_in_under_a_minute(synth, rig5):
    det, poses, obs, t_detect = synth
    t0 = time.perf_counter()
    result = calibrate(obs, det)
    t_cal = time.perf_counter() - t0
    err = pose_errors(rig5, poses[0], result.rig)
    print(f"\nsynthetic, intrinsics from scratch: detection {t_detect:.1f} s, calibration {t_cal:.1f} s, "
          f"max centre error {err[:, 0].max():.3f} mm, max rotation error {err[:, 1].max():.4f} deg\n"
          + result.report.text())
    assert t_detect + t_cal < 60
    assert err[:, 0].max() < 0.5 and err[:, 1].max() < 0.1
    for c in result.rig.cameras:
        np.testing.assert_allclose(c.K, rig5[c.name].K, atol=2.0)
    rep = result.report
    assert abs(rep.edge_median_mm / 12.0 - 1) < 0.01 and rep.edges > 1000
    assert all(c.rms_px < 0.5 and c.views_used >= 70 for c in rep.cameras)
    assert rep.problems() == []


def test_recovers_the_sim_rig_with_given_or_refined_intrinsics(synth, rig5):
    det, poses, obs, _ = synth
    given = calibrate(obs, det, given=rig5)
    refined = calibrate(obs, det, refine_intrinsics=True)
    for result in (given, refined):
        err = pose_errors(rig5, poses[0], result.rig)
        print(f"\nmax centre error {err[:, 0].max():.3f} mm, rotation {err[:, 1].max():.4f} deg")
        assert err[:, 0].max() < 0.5 and err[:, 1].max() < 0.1
    assert given.intrinsics is None and given.report.cameras[0].intrinsics_rms_px is None


def test_world_frame_is_the_floor_board(synth, rig5):
    det, poses, obs, _ = synth
    result = calibrate(obs, det, given=rig5, origin_sync=0)
    # the floor board's corners lie on z = 0 with x, y as the print (y negated: z is up)
    T = result.extrinsics.board_poses[0]
    X = det.object_points @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(X, det.object_points * [1, -1, -1], atol=1e-9)
    assert np.all(result.rig.centers[:, 2] > 50)          # the cameras look down from above


def test_a_camera_that_never_sees_the_board_is_named(synth):
    det, _, obs, _ = synth
    uv = obs.uv.copy()
    uv[2] = np.nan
    blind = replace(obs, uv=uv, marker_frames=np.where(np.arange(5) == 2, 0, obs.marker_frames))
    with pytest.raises(CalibrationError, match=r"camera left2: never sees .*inverted") as e:
        calibrate(blind, det)
    assert "left0" not in str(e.value)


def test_a_camera_without_shared_views_is_named(synth):
    det, _, obs, _ = synth
    uv = obs.uv.copy()
    alone = np.isfinite(uv[4, :, :, 0]).sum(-1) >= 6
    alone &= np.arange(len(alone)) % 2 == 0
    uv[:4, alone] = np.nan                  # left4 sees the board only when nobody else does
    uv[4, ~alone] = np.nan
    lonely = replace(obs, uv=uv)
    with pytest.raises(CalibrationError, match=r"camera\(s\) left4 never see the board at the same "
                                               r"time as .*record more frames"):
        calibrate(lonely, det)


@pytest.mark.parametrize("wrong", [dict(columns=6), dict(columns=4), dict(rows=6, legacy_pattern=True)])
def test_a_wrong_board_definition_says_what_to_check(rig5, wrong):
    printed = Board(columns=5, rows=6) if "legacy_pattern" in wrong else Board()
    told = Board(**{**printed.model_dump(), **wrong})
    poses = board_poses(printed, 6, seed=3)
    obs = collect(frame_sets(rig5, printed, poses), BoardDetector(told), tuple(rig5.names))
    with pytest.raises(CalibrationError, match="check columns/rows/dictionary/legacy_pattern"):
        check(obs)


def test_calibrate_command_on_videos(tmp_path, rig5):
    board = Board()
    (tmp_path / "board.toml").write_text('[board]\ncolumns = 5\nrows = 7\nsquare_mm = 12.0\n'
                                         'marker_mm = 9.0\ndictionary = "DICT_4X4_1000"\n')
    assert load_board(tmp_path / "board.toml") == board
    videos = tmp_path / "videos"
    videos.mkdir()
    writers = [cv2.VideoWriter(str(videos / f"{n}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
               for n in rig5.names]
    for _, images in frame_sets(rig5, board, board_poses(board, 30, seed=5)):
        for w, im in zip(writers, images):
            w.write(cv2.cvtColor(im, cv2.COLOR_GRAY2BGR))
    for w in writers:
        w.release()
    assert open_source(videos).names == tuple(rig5.names)
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    out = tmp_path / "rig.toml"
    args = p.parse_args(["calibrate", "--videos", str(videos), "--board", str(tmp_path / "board.toml"),
                         "--out", str(out), "--report", str(tmp_path / "report.txt")])
    assert args.func(args) == 0
    rig = load_rig(out)
    assert rig.names == rig5.names
    assert "board squares" in (tmp_path / "report.txt").read_text()
    with pytest.raises(CalibrationError, match="no videos"):
        open_source(tmp_path)


def test_calibrate_command_on_a_recorded_session(tmp_path, rig5):
    from drivers.record import SessionWriter
    from drivers.source import CameraInfo, Frame
    from drivers.sync import make_frameset

    from appliance.geometry.rig import Camera, Rig, save_rig

    names = [f"array0/cam{i}" for i in range(5)]
    given = Rig(Camera(n, c.size, c.K, c.dist, c.R, c.t) for n, c in zip(names, rig5.cameras))
    save_rig(given, tmp_path / "given.toml")
    board = Board()
    (tmp_path / "board.toml").write_text('columns = 5\nrows = 7\nsquare_mm = 12.0\nmarker_mm = 9.0\n')
    session = tmp_path / "session"
    infos = [CameraInfo(n, 640, 480, 10.0) for n in names]
    with SessionWriter(session, infos) as w:
        for k, images in frame_sets(rig5, board, board_poses(board, 12, seed=7)):
            frames = [Frame(n, cv2.cvtColor(im, cv2.COLOR_GRAY2BGR), 10**9 + k * 10**8, k)
                      for n, im in zip(names, images)]
            w.write(make_frameset(k, names, frames))
    src = open_source(session)
    assert (src.kind, src.names) == ("session", tuple(names))
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    out = tmp_path / "rig.toml"
    args = p.parse_args(["calibrate", "--videos", str(session), "--board", str(tmp_path / "board.toml"),
                         "--out", str(out), "--intrinsics", str(tmp_path / "given.toml"),
                         "--reference", "array0/cam2", "--every", "2"])
    assert args.func(args) == 0
    rig = load_rig(out)
    assert rig.names == names
    for a, b in zip(rig.cameras, given.cameras):
        np.testing.assert_allclose(a.K, b.K)
