"""appliance.pipeline.build: a V4L2 array that starts without a camera and finds it under any node;
a rig that does not name the source's cameras is refused before any 3D is made."""
from __future__ import annotations

from pathlib import Path

import pytest

from appliance.config import parse_config
from appliance.errors import CalibrationError, ConfigError
from appliance.geometry.rig import save_rig
from appliance.pipeline.build import build_rig, build_source, build_v4l2, check_rig
from appliance.sim.rigs import sim_rig
from drivers.source import SourceError
from test_drivers_sysfs import add_camera


def v4l2_config(root: Path, serials: list[str], **extra) -> object:
    return parse_config({"source": {"type": "v4l2", "v4l2": {
        "sysfs_root": str(root), "reopen_max_s": 0.5,
        "cameras": [{"name": f"cam{i}", "serial": s} for i, s in enumerate(serials)]}}, **extra})


def test_a_camera_absent_at_start_is_a_missing_view_not_an_error(tmp_path: Path):
    root = tmp_path / "sys"
    add_camera(root, 0, "1-2.1", "EV0-CAM0")
    src = build_v4l2(v4l2_config(root, ["EV0-CAM0", "EV0-CAM1"]))
    src.open()          # cam0's node is /dev/video0, absent here: both are waited for, neither is fatal
    try:
        assert sorted(src.missing()) == ["cam0", "cam1"]
        assert src.missing()["cam1"].startswith("cam1: no V4L2 capture device with serial=EV0-CAM1 (found: "
                                                "video0 (1-2.1, serial EV0-CAM0, 0c45:6366)); plug")
        assert src.missing()["cam0"] == ("camera cam0: /dev/video0 does not exist; is the camera plugged "
                                         "in? (`ls -l /dev/easyvis /dev/video*`)")
        assert src.read(timeout_s=0.1) is None
    finally:
        src.close()


def test_record_wants_every_camera_at_the_start(tmp_path: Path):
    root = tmp_path / "sys"
    add_camera(root, 0, "1-2.1", "EV0-CAM0")
    src, _ = build_source(v4l2_config(root, ["EV0-CAM0", "EV0-CAM1"]), strict=True)
    with pytest.raises(SourceError) as err:
        src.open()
    assert str(err.value).splitlines()[1].startswith("cam1: no V4L2 capture device with serial=EV0-CAM1")


def test_two_cameras_with_one_identity_is_a_config_error(tmp_path: Path):
    with pytest.raises(ConfigError) as err:
        build_v4l2(v4l2_config(tmp_path, ["EV0-CAM0", "EV0-CAM0"]))
    assert str(err.value) == ("source.v4l2.cameras: cam1 and cam0 both have serial=EV0-CAM0; give each "
                              "camera its own serial, or port= where serials repeat")


def test_a_rig_of_other_cameras_is_refused_naming_file_names_and_fix(tmp_path: Path):
    rig = sim_rig(["left"])
    cal = tmp_path / "rig.toml"
    save_rig(rig, cal)
    cfg = v4l2_config(tmp_path, ["A", "B", "C", "D", "E"], calibration={"file": str(cal)})
    with pytest.raises(CalibrationError) as err:
        check_rig(cfg, build_rig(cfg), [f"cam{i}" for i in range(5)])
    assert str(err.value) == (
        f"calibration file {cal} names the cameras left0, left1, left2, left3, left4; the source "
        f"(source.type = \"v4l2\") has cam0, cam1, cam2, cam3, cam4. The 3D would be wrong: rename the "
        f"cameras in [[source.v4l2.cameras]] to the rig's names, or calibrate these cameras with "
        f"`appliance calibrate`")
    with pytest.raises(CalibrationError) as err:
        check_rig(cfg, build_rig(cfg), ["left1", "left0", "left2", "left3", "left4"])
    assert str(err.value) == (
        f"calibration file {cal} lists the cameras as left0, left1, left2, left3, left4; the source "
        f"(source.type = \"v4l2\") delivers them as left1, left0, left2, left3, left4. List the cameras "
        f"in the config in the rig's order")
    check_rig(cfg, build_rig(cfg), rig.names)       # the same names in the same order: fine


def test_the_simulators_rig_against_a_replay_of_other_cameras(tmp_path: Path):
    cfg = parse_config({"source": {"type": "replay", "replay": {"path": str(tmp_path)}}})
    with pytest.raises(CalibrationError) as err:
        check_rig(cfg, build_rig(cfg), ["cam_0", "cam_1"])
    assert str(err.value) == (
        "the simulator's rig (calibration.file is empty) names the cameras left0, left1, left2, left3, "
        "left4; the source (source.type = \"replay\") has cam_0, cam_1. The 3D would be wrong: set "
        "calibration.file to the calibration these cameras were taken with (a recorded session carries "
        "its own), or calibrate them with `appliance calibrate`")
