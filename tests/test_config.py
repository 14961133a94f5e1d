"""Config files: the shipped ones load; a typo is an error naming the file, key path and what is allowed."""
from pathlib import Path

import pytest

from appliance.cli import main
from appliance.config import load_config
from appliance.errors import ConfigError

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.mark.parametrize("name,views", [("box-5cam.toml", 5), ("box-10cam.toml", 10)])
def test_shipped_configs(name, views):
    from appliance.pipeline.build import build_rig

    cfg = load_config(CONFIG / name)
    assert len(build_rig(cfg)) == views
    assert cfg.zenoh.multicast_scouting is False
    assert all(e.startswith("tcp/127.0.0.1:") for e in cfg.zenoh.listen)


def test_unknown_key_names_file_path_and_allowed(tmp_path):
    p = tmp_path / "box.toml"
    p.write_text("[detector]\nmodle = 'x.onnx'\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value) == (f"{p}: detector.modle: unknown key; allowed here: came_in_px, "
                            "conf_threshold, cpu_graph, defer_async, defer_full, follow_lead, follow_min_peak, follow_settle_px, full_every, head_model, "
                            "head_threads, input, iou_threshold, kpt_conf_threshold, max_batch, max_windows, model, "
                            "narrow_calls, oks_sigmas, pose_every, providers, refine, shaft_point_mm, staggered, "
                            "threads, type, window, window_gate, window_merge")


def test_bad_value_names_allowed_values(tmp_path):
    p = tmp_path / "box.toml"
    p.write_text("[source]\ntype = 'usb'\n[source.fake]\nfps = -1\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    lines = str(e.value).splitlines()
    assert f"{p}: source.type: Input should be 'fake', 'v4l2' or 'replay'" in lines
    assert f"{p}: source.fake.fps: Input should be greater than 0" in lines


def test_nested_list_key(tmp_path):
    p = tmp_path / "box.toml"
    p.write_text("[[render.viewpoints]]\nname = 'top'\neye = [0, 0, 300]\nfov = 40\n")
    with pytest.raises(ConfigError, match=r"render.viewpoints.0.fov: unknown key; allowed here: eye, fov_deg, height, name, target, up, width"):
        load_config(p)


def test_not_toml_and_missing(tmp_path):
    p = tmp_path / "box.toml"
    p.write_text("[detector\n")
    with pytest.raises(ConfigError, match=r"box.toml: not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match=r"nope.toml: config file not found"):
        load_config(tmp_path / "nope.toml")


def test_config_check_command(tmp_path, capsys):
    assert main(["config", "check", str(CONFIG / "box-5cam.toml")]) == 0
    assert "ok" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("boxx = 1\n")
    assert main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("appliance: error: ") and "boxx: unknown key" in err and "Traceback" not in err


def test_hardware_config_parses():
    cfg = load_config(CONFIG / "box-v4l2.toml")
    assert cfg.source.type == "v4l2"
    assert [c.serial for c in cfg.source.v4l2.cameras] == [f"EV0-CAM{i}" for i in range(5)]
    assert cfg.detector.providers[-1] == "CPUExecutionProvider"


def test_a_directory_or_unreadable_file_is_a_clear_error(tmp_path):
    import os

    with pytest.raises(ConfigError) as e:
        load_config(tmp_path)
    assert str(e.value) == f"{tmp_path}: is a directory, not a config file; name the .toml file in it"
    p = tmp_path / "box.toml"
    p.write_text("box = 'b'\n")
    p.chmod(0)
    try:
        if os.access(p, os.R_OK):          # root reads anything: nothing to test
            pytest.skip("running as root: every file is readable")
        with pytest.raises(ConfigError, match=r"box.toml: cannot read the config file \(permission denied\)"):
            load_config(p)
    finally:
        p.chmod(0o644)


def test_cli_says_so_without_a_traceback(tmp_path, capsys):
    from appliance.cli import main

    assert main(["config", "check", str(tmp_path)]) != 0
    err = capsys.readouterr().err
    assert "is a directory, not a config file" in err and "Traceback" not in err
