"""appliance doctor: against the fake array, an empty sysfs tree, a stalled array, a drifted rig, a recording.

Every config is a temp TOML with a 10-frame clip (rendered once, then cached),
an oracle or a missing model, and Zenoh on a free loopback port.
"""
from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import pytest

from appliance.tools import doctor
from appliance.cli import main
from appliance.config import load_config
from appliance.tools.doctor import FAIL, PASS, SKIP, WARN, diagnose, exit_code
from loopback import free_port

FRAMES = "10"
CAMERA_LINES = ("cameras", "frames", "exposure", "sync")


def write_config(tmp_path: Path, extra: str = "", detector: str = 'type = "oracle"',
                 zenoh: str | None = None, name: str = "box.toml") -> Path:
    zenoh = zenoh or f'listen = ["tcp/127.0.0.1:{free_port()}"]'
    path = tmp_path / name
    path.write_text(f"[source.fake]\nclip_frames = 10\n\n[detector]\n{detector}\n\n"
                    f"[zenoh]\n{zenoh}\n\n{extra}\n")
    return path


def run_json(path: Path, capsys) -> tuple[int, dict[str, dict]]:
    rc = main(["doctor", "--config", str(path), "--frames", FRAMES, "--json"])
    out = json.loads(capsys.readouterr().out)
    assert isinstance(out, list) and all(set(c) == {"check", "status", "detail", "fix", "data"} for c in out)
    return rc, {c["check"]: c for c in out}


def by_name(checks) -> dict:
    return {c.name: c for c in checks}


@pytest.fixture(autouse=True)
def _state_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    monkeypatch.setattr(doctor, "DISPLAY_WAIT_S", 0.3)


@pytest.fixture
def display():
    """A display on its own port (a peer declaring its liveliness token), for the doctor to connect to."""
    from appliance.config.models import Zenoh
    from appliance.publish.publisher import open_session

    port = free_port()
    session = open_session(Zenoh(listen=[f"tcp/127.0.0.1:{port}"]))
    token = session.liveliness().declare_token("easyvis/box0/display/test-display")
    yield port
    token.undeclare()
    session.close()


def test_default_fake_config_passes_camera_egl_zenoh_lines_and_fails_a_missing_model(tmp_path, capsys):
    # the default detector (onnx), its model file absent: the BPE check falls back to the oracle
    missing = tmp_path / "missing.onnx"
    path = write_config(tmp_path, detector=f'type = "onnx"\nmodel = "{missing}"')
    t0 = time.monotonic()
    rc, checks = run_json(path, capsys)
    assert time.monotonic() - t0 < 15
    for name in (*CAMERA_LINES, "calibration", "calibration.age", "egl", "zenoh", "disk"):
        assert checks[name]["status"] == PASS, checks[name]
    assert checks["cameras"]["detail"].startswith("5 simulated cameras (fake trocar array): left0,")
    assert checks["frames"]["data"]["fps"]["left0"] == pytest.approx(30.0, rel=0.05)
    assert checks["model"]["status"] == FAIL
    assert checks["model"]["detail"] == (f"{missing}: model file not found; set detector.model in the config "
                                         f"or export one with `appliance train --export {missing}`")
    assert checks["model"]["fix"].startswith("set detector.model to an exported YOLOv8-Pose ONNX")
    assert checks["model.speed"]["status"] == SKIP
    bpe = checks["calibration.bpe"]
    assert bpe["status"] == PASS and bpe["data"]["bpe_px"] < 0.5
    assert "(oracle: the simulator's ground truth, as the model did not load)" in bpe["detail"]
    assert checks["zenoh.displays"] == {"check": "zenoh.displays", "status": WARN, "detail": "no display subscribed",
                                        "fix": "start `appliance watch --connect <this box>` on the display PC, "
                                               "or check the network", "data": {"displays": 0}}
    assert rc == 2


def test_all_pass_exits_0_and_a_display_is_counted(tmp_path, capsys, display):
    zenoh = f'listen = ["tcp/127.0.0.1:{free_port()}"]\nconnect = ["tcp/127.0.0.1:{display}"]'
    rc, checks = run_json(write_config(tmp_path, zenoh=zenoh), capsys)
    assert {c["status"] for c in checks.values()} <= {PASS, SKIP}, checks
    assert checks["zenoh.displays"]["detail"] == "1 display(s) subscribed"
    assert checks["model"]["detail"] == "detector.type = oracle: the simulator's ground truth, no model"
    assert rc == 0


def test_a_warning_exits_1_and_the_table_shows_the_fix(tmp_path, capsys):
    rc = main(["doctor", "--config", str(write_config(tmp_path)), "--frames", FRAMES])
    out = capsys.readouterr().out
    assert rc == 1
    lines = out.splitlines()
    assert lines[0].split() == ["CHECK", "STATUS", "DETAIL"]
    i = next(n for n, line in enumerate(lines) if line.startswith("zenoh.displays"))
    assert lines[i].split()[1] == "WARN"
    assert lines[i + 1].strip().startswith("fix: start `appliance watch")
    assert lines[-1].startswith("doctor: ") and lines[-1].endswith("works, with warnings")


def test_old_calibration_warns(tmp_path, capsys):
    from appliance.geometry.rig import save_rig
    from appliance.sim.rigs import sim_rig

    rig = tmp_path / "rig.toml"
    save_rig(sim_rig(["left"]), rig)
    old = time.time() - 120 * 86400
    os.utime(rig, (old, old))
    cfg = load_config(write_config(tmp_path, extra=f'[calibration]\nfile = "{rig}"\nmax_age_days = 90'))
    checks = by_name(diagnose(cfg, frames=10))
    age = checks["calibration.age"]
    assert (age.status, age.detail) == (WARN, "calibrated 120 days ago (file date), more than "
                                              "calibration.max_age_days = 90")
    assert checks["calibration"].status == PASS and checks["calibration.bpe"].status == PASS


def test_no_cameras(tmp_path, capsys):
    (tmp_path / "sys").mkdir()
    extra = (f'[source]\ntype = "v4l2"\n\n[source.v4l2]\nsysfs_root = "{tmp_path / "sys"}"\n\n'
             f'[[source.v4l2.cameras]]\nname = "cam0"\nserial = "EV0-CAM0"\n')
    rc, checks = run_json(write_config(tmp_path, extra=extra, detector='type = "onnx"'), capsys)
    cams = checks["cameras"]
    assert (cams["status"], cams["detail"]) == (FAIL, "no cameras found")
    assert cams["fix"].startswith("check the USB cable and the udev rules")
    for name in ("frames", "exposure", "sync"):
        assert (checks[name]["status"], checks[name]["detail"]) == (SKIP, "no cameras")
    assert checks["calibration.bpe"]["status"] == SKIP
    assert rc == 2


def test_cameras_but_no_frames(tmp_path):
    from appliance.pipeline.build import build_source

    cfg = load_config(write_config(tmp_path))
    source, clip = build_source(cfg)
    source.stalled = set(source.cameras)        # every camera on, none delivering
    t0 = time.monotonic()
    checks = by_name(diagnose(cfg, frames=10, source=source, clip=clip))
    assert time.monotonic() - t0 < 8
    assert checks["cameras"].status == PASS
    frames = checks["frames"]
    assert frames.status == FAIL
    assert frames.detail == "cameras found but no frames within 1.5 s"
    assert frames.fix.startswith("check exposure/trigger/bandwidth")
    for name in ("exposure", "sync"):
        assert checks[name].status == SKIP
    assert (checks["calibration.bpe"].status, checks["calibration.bpe"].detail) == (SKIP, "no frames")
    assert exit_code(list(checks.values())) == 2


def test_one_dead_camera_is_named(tmp_path):
    from appliance.pipeline.build import build_source

    cfg = load_config(write_config(tmp_path))
    source, clip = build_source(cfg)
    source.stalled = {"left3"}
    frames = by_name(diagnose(cfg, frames=10, source=source, clip=clip))["frames"]
    assert (frames.status, frames.detail) == (FAIL, "no frames from left3 in 10 frame sets (the other "
                                                    "cameras deliver)")


def test_frames_but_bad_calibration(tmp_path):
    from appliance.geometry.rig import save_rig
    from appliance.sim.rigs import perturb, sim_rig

    rig = tmp_path / "drifted.toml"
    save_rig(perturb(sim_rig(["left"]), 2.0, 5.0), rig)
    cfg = load_config(write_config(tmp_path, extra=f'[calibration]\nfile = "{rig}"'))
    checks = by_name(diagnose(cfg, frames=10))
    for name in CAMERA_LINES:
        assert checks[name].status == PASS, checks[name]
    assert checks["calibration"].status == PASS            # right cameras and sizes: the poses are off
    bpe = checks["calibration.bpe"]
    assert bpe.status == FAIL
    assert bpe.detail.startswith("drifted rig: ")
    assert bpe.data["bpe_px"] > doctor.BPE_FAIL_PX
    assert bpe.fix == "recalibrate with `appliance calibrate` (a camera moved since calibration)"


def test_calibration_of_other_cameras_fails_on_the_calibration_line(tmp_path):
    from appliance.geometry.rig import save_rig
    from appliance.sim.rigs import sim_rig

    rig = tmp_path / "right.toml"
    save_rig(sim_rig(["right"]), rig)
    cfg = load_config(write_config(tmp_path, extra=f'[calibration]\nfile = "{rig}"'))
    checks = by_name(diagnose(cfg, frames=10))
    assert all(checks[n].status == PASS for n in CAMERA_LINES)
    cal = checks["calibration"]
    assert cal.status == FAIL
    assert cal.detail == (f"{rig} has cameras ['right0', 'right1', 'right2', 'right3', 'right4'], the source "
                          f"has ['left0', 'left1', 'left2', 'left3', 'left4']")
    assert checks["calibration.bpe"].status == SKIP


def test_recorded_session(tmp_path, capsys):
    from appliance.tools.record import record

    path = write_config(tmp_path)
    cfg = load_config(path)
    rec = record(cfg, path, tmp_path / "session", frames=12)
    rc, checks = run_json(rec.replay_config, capsys)
    assert checks["cameras"]["status"] == PASS
    assert checks["cameras"]["detail"].startswith(f"5 cameras in recording {tmp_path / 'session'} (easyvis, "
                                                  f"12 frame sets)")
    for name in ("frames", "exposure", "sync", "calibration", "egl", "zenoh"):
        assert checks[name]["status"] == PASS, checks[name]
    assert checks["calibration"]["detail"].startswith(f"{tmp_path / 'session' / 'calibration.toml'}: 5 cameras match")
    if checks["model"]["status"] == FAIL:
        # a replay has no simulator truth: without a model there is no live BPE, and the doctor says so
        assert checks["calibration.bpe"]["detail"] == "no detector: the model did not load"
        assert rc == 2


def test_a_recording_that_is_not_there(tmp_path, capsys):
    extra = f'[source]\ntype = "replay"\n\n[source.replay]\npath = "{tmp_path / "nothing"}"\n'
    rc, checks = run_json(write_config(tmp_path, extra=extra), capsys)
    cams = checks["cameras"]
    assert cams["status"] == FAIL
    assert cams["detail"].startswith(f"{tmp_path / 'nothing'}: not a recorded session")
    assert checks["frames"]["status"] == SKIP
    assert rc == 2


def add_sysfs_camera(root: Path, node: int, port: str, serial: str) -> None:
    """One UVC camera as the kernel lays it out (USB device, interface, capture node); no /dev node."""
    usb = root / "devices/pci0000:00/0000:00:14.0/usb1/1-2" / port
    iface = usb / f"{port}:1.0"
    vdir = iface / "video4linux" / f"video{node}"
    vdir.mkdir(parents=True)
    for name, text in (("idVendor", "0c45"), ("idProduct", "6366"), ("serial", serial)):
        (usb / name).write_text(text + "\n")
    (iface / "bInterfaceNumber").write_text("00\n")
    (vdir / "name").write_text("USB 2.0 Camera\n")
    (vdir / "index").write_text("0\n")
    (vdir / "device").symlink_to(f"../../../{iface.name}")
    cls = root / "class" / "video4linux"
    cls.mkdir(parents=True, exist_ok=True)
    (cls / f"video{node}").symlink_to(os.path.relpath(vdir, cls))


def test_v4l2_cameras_mapped_but_not_streaming(tmp_path):
    root = tmp_path / "sys"
    add_sysfs_camera(root, 0, "1-2.1", "EV0-CAM0")
    add_sysfs_camera(root, 2, "1-2.2", "EV0-CAM1")
    extra = (f'[source]\ntype = "v4l2"\n\n[source.v4l2]\nsysfs_root = "{root}"\n\n'
             '[[source.v4l2.cameras]]\nname = "cam0"\nserial = "EV0-CAM0"\n\n'
             '[[source.v4l2.cameras]]\nname = "cam1"\nserial = "EV0-CAM1"\n')
    checks = by_name(diagnose(load_config(write_config(tmp_path, extra=extra)), frames=5))
    cams = checks["cameras"]
    assert cams.status == PASS
    assert cams.detail == ("2 cameras mapped: cam0=video0 (1-2.1, serial EV0-CAM0, 0c45:6366), "
                           "cam1=video2 (1-2.2, serial EV0-CAM1, 0c45:6366)")
    frames = checks["frames"]
    assert frames.status == FAIL
    assert frames.detail.startswith("cameras found but they do not stream: camera cam0: /dev/video0 does not "
                                    "exist;")
    assert "\n" not in frames.detail
    assert (checks["calibration"].status, checks["calibration"].detail) == (
        FAIL, "calibration.file is empty: the simulator's rig does not describe real cameras")


def test_a_running_appliance_on_the_port_is_checked_through(tmp_path, display):
    from appliance.config.models import Zenoh
    from appliance.publish.publisher import Publisher

    port = free_port()
    running = Publisher(Zenoh(listen=[f"tcp/127.0.0.1:{port}"], connect=[f"tcp/127.0.0.1:{display}"]), "box0")
    try:
        cfg = load_config(write_config(tmp_path, zenoh=f'listen = ["tcp/127.0.0.1:{port}"]'))
        checks = by_name(doctor._zenoh(cfg))
    finally:
        running.close()
    assert (checks["zenoh"].status, checks["zenoh"].detail) == (
        PASS, f"the running appliance (easyvis/box0) holds tcp/127.0.0.1:{port}; checked through it")
    assert checks["zenoh.displays"].detail == "1 display(s) subscribed"


def test_a_port_held_by_another_program_fails(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        cfg = load_config(write_config(tmp_path, zenoh=f'listen = ["tcp/127.0.0.1:{port}"]'))
        t0 = time.monotonic()
        checks = by_name(doctor._zenoh(cfg))
        assert time.monotonic() - t0 < 5
    assert checks["zenoh"].status == FAIL
    assert "Address already in use" in checks["zenoh"].detail
    assert checks["zenoh"].fix.startswith("stop the program that listens there")
    assert checks["zenoh.displays"].status == SKIP


def test_shipped_model_on_the_exact_rig_is_not_called_a_drifted_rig(tmp_path, capsys):
    # The model's grasper keypoints are several px off; its bean centres about one: the rig is
    # judged by the beans, so the exact simulated rig passes.
    shipped = Path(__file__).resolve().parents[1] / "models" / "easyvis-pose.onnx"
    if not shipped.is_file():
        pytest.skip(f"no shipped model at {shipped}")
    _, checks = run_json(write_config(tmp_path, detector=f'type = "onnx"\nmodel = "{shipped}"'), capsys)
    bpe = checks["calibration.bpe"]
    assert bpe["status"] == "pass", bpe["detail"]
    assert bpe["data"]["probe"] == "bean centres, median" and bpe["data"]["bpe_px"] < 3.0
    # which graph runs: the export rewritten for the CPU (detect/graph.py), checked at load
    graph = "rewritten for the CPU (split convolutions, raw head), checked"
    assert checks["model"]["detail"].endswith(f"; graph: {graph}") and checks["model"]["data"]["graph"] == graph


def test_ports_that_no_tool_goes_through_warn(tmp_path, capsys):
    from appliance.sim.motion import PORTS

    none = by_name(diagnose(load_config(write_config(tmp_path)), frames=10))["calibration.ports"]
    assert (none.status, none.detail) == (SKIP, "no [reconstruct] ports listed: the shaft direction "
                                                "comes from eq. 1-2 alone")
    right = ", ".join(map(str, PORTS["right"]))
    good = by_name(diagnose(load_config(write_config(tmp_path, f"[reconstruct]\nports = [[{right}]]")),
                            frames=10))["calibration.ports"]
    assert good.status == PASS and good.data["through_port"] == [good.data["tool_poses"]]
    assert good.data["tool_poses"] >= 5
    bad = by_name(diagnose(load_config(write_config(tmp_path, "[reconstruct]\nports = [[0.0, 160.0, 160.0]]")),
                           frames=10))["calibration.ports"]
    assert bad.status == WARN and bad.detail.startswith(f"0 of {bad.data['tool_poses']} tool poses through a listed port")
    assert "[reconstruct] ports" in bad.fix


def _head_config(tmp_path, head: Path) -> Path:
    models = Path(__file__).resolve().parents[1] / "models"
    return write_config(tmp_path, detector=f'type = "onnx"\nmodel = "{models / "easyvis-pose.onnx"}"\n'
                        f'head_model = "{head}"\nfull_every = 8\nstaggered = true\npose_every = 0')


def test_the_shipped_head_model_is_named_with_its_crops_and_peaks(tmp_path, capsys):
    head = Path(__file__).resolve().parents[1] / "models" / "easyvis-head.onnx"
    if not head.is_file():
        pytest.skip(f"no shipped head model at {head}")
    _, checks = run_json(_head_config(tmp_path, head), capsys)
    c = checks["model.head"]
    assert c["status"] == "pass", c
    assert c["detail"] == ("easyvis-head.onnx: crops scaled to a 34 px jaw reach; "
                           "a lost head stops being followed")
    assert c["data"]["peaks"] is True and c["data"]["follows"] is True


def test_a_head_model_without_peaks_that_follows_alone_warns(tmp_path, capsys):
    onnx = pytest.importorskip("onnx", reason="the training extra (onnx) edits ONNX graphs")
    from appliance.detect.head import PEAKS

    head = Path(__file__).resolve().parents[1] / "models" / "easyvis-head.onnx"
    if not head.is_file():
        pytest.skip(f"no shipped head model at {head}")
    m = onnx.load(str(head))
    m.graph.node.remove(next(n for n in m.graph.node if PEAKS in n.output))
    m.graph.output.remove(next(o for o in m.graph.output if o.name == PEAKS))
    old = tmp_path / "old-head.onnx"
    onnx.save(m, str(old))
    _, checks = run_json(_head_config(tmp_path, old), capsys)
    c = checks["model.head"]
    assert c["status"] == "warn", c
    assert c["detail"] == ("old-head.onnx: crops scaled to a 34 px jaw reach; no peaks output, so a tool "
                           "withdrawn between full passes leaves phantom poses for up to 8 frame sets")
    assert c["fix"].startswith("retrain it with `appliance train-head`")


def test_a_guided_detector_is_timed_as_the_daemon_runs_it(tmp_path, capsys):
    """With whole frames only every so often (detector.full_every > 1), model.speed times the
    guided stage over the capture's consecutive frame sets, tracked, not a whole pass of every
    view (which the daemon runs only when it has lost the tools)."""
    models = Path(__file__).resolve().parents[1] / "models"
    if not (models / "easyvis-head.onnx").is_file():
        pytest.skip("no shipped models")
    _, checks = run_json(_head_config(tmp_path, models / "easyvis-head.onnx"), capsys)
    c = checks["model.speed"]
    n = 2 * int(FRAMES) - 2                      # forwards, backwards, less the first
    assert c["data"]["frame_sets"] == n, c
    assert 1 <= c["data"]["full_passes"] < n and c["data"]["window_passes"] >= n // 2, c
    assert f"({n} frame sets as the daemon runs them: each view's whole frame once in 8" in c["detail"]
    assert "a whole pass of 5 views" in c["detail"] and c["data"]["whole_pass_ms"] > 0
