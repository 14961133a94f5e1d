"""Sync as the daemon shows it (issue 24): hardware sync built from the config, the sync
figures in the live stats and the status message, the same figures in doctor's sync line,
and a skew or drift over the tolerance as a warning in the journal and in STATUS=."""
from __future__ import annotations


import numpy as np
import pytest

from appliance.config import parse_config
from appliance.errors import ConfigError
from appliance.pipeline.build import build_source, build_sync, sync_tolerance_ns
from appliance.pipeline.stats import LoopStats
from appliance.publish.schema import StatsMessage
from appliance.service.daemon import SyncLog, status_line
from drivers.source import Frame
from drivers.sync import HardwareSync, SoftwareSync, make_frameset
from loopback import free_port as _port

MS = 1_000_000
CAMS = ("cam0", "cam1", "cam2")


def v4l2_cfg(**v4l2):
    base = {"cameras": [{"name": c, "serial": f"EV0-{c.upper()}"} for c in CAMS]}
    return parse_config({"source": {"type": "v4l2", "v4l2": {**base, **v4l2}}})


def test_hardware_sync_is_built_from_the_arrays():
    cfg = v4l2_cfg(sync="hardware", fps=30, sync_tolerance_ms=2.0,
                   arrays=[{"name": "left", "vid": 0x1D6B, "pid": 0x0104, "serial": "L1"},
                           {"name": "right", "vid": 0x1D6B, "pid": 0x0104, "serial": "R1"}])
    sync, trigger = build_sync(cfg)
    assert isinstance(sync, HardwareSync) and sync.cameras == CAMS
    assert (sync.tolerance_ns, sync.period_ns) == (2 * MS, 33_333_333)
    assert [(a.name, a.usb_id, a.serial) for a in trigger.arrays] == [
        ("left", "1d6b:0104", "L1"), ("right", "1d6b:0104", "R1")]
    assert trigger.rate_hz == 30.0 and not trigger.running     # looked up on USB at start only
    source, _ = build_source(cfg)
    assert source.trigger is not None and isinstance(source.sync, HardwareSync)
    assert {c.backend for c in source.cameras} == {"ioctl"}
    assert {c.backend for c in build_source(v4l2_cfg(backend="opencv"))[0].cameras} == {"opencv"}


def test_software_sync_takes_the_configured_tolerance():
    sync, trigger = build_sync(v4l2_cfg(sync_tolerance_ms=5.0))
    assert isinstance(sync, SoftwareSync) and sync.tolerance_ns == 5 * MS and trigger is None


def test_hardware_sync_without_arrays_or_with_a_tolerance_of_half_a_frame():
    with pytest.raises(ConfigError) as err:
        build_sync(v4l2_cfg(sync="hardware"))
    assert str(err.value).startswith('source.v4l2.sync = "hardware" needs the trocar arrays\' USB devices: '
                                     'add a [[source.v4l2.arrays]] per array')
    with pytest.raises(ConfigError, match=r"must be under half the frame period \(8.3 ms at 60 fps\)"):
        build_sync(v4l2_cfg(sync="hardware", fps=60, sync_tolerance_ms=9.0, arrays=[{"name": "left"}]))


def skewed_sets(n: int, late_ns: int = 0, drop: tuple[int, ...] = ()) -> list:
    """n frame sets at 30 fps; cam2 late_ns behind the others, its frames `drop` lost."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        t = 10_000 * MS + k * 33_333_333
        frames = [Frame("cam0", None, t + int(rng.normal(0, 100_000)), k), Frame("cam1", None, t, k),
                  None if k in drop else Frame("cam2", None, t + late_ns, k)]
        out.append(make_frameset(k, CAMS, frames))
    return out


def test_live_stats_and_doctor_show_the_same_figures():
    """One computation: the doctor's sync line and the live stats, fed the same frame sets, give
    the same numbers; the status message carries them."""
    from appliance.tools.doctor.cameras import _sync
    from appliance.tools.doctor.checks import Capture
    from drivers.source import CameraInfo

    cfg = v4l2_cfg(sync_tolerance_ms=4.0)
    sets = skewed_sets(90, late_ns=5 * MS, drop=(40, 41))
    counts = {c: {"driver_dropped": 0, "corrupt": 0, "late": 0} for c in CAMS}
    stats = LoopStats(list(CAMS), sync_tolerance_ns=sync_tolerance_ns(cfg, 30.0), sync_counts=lambda: counts)
    for fs in sets:
        stats.synced(fs)
    snap = stats.snapshot("box0")
    cap = Capture([CameraInfo(c, 640, 480, 30.0) for c in CAMS], timing=sets, counts=counts)
    cap.stamps = [[f and f.capture_ns for f in fs.frames] for fs in sets]
    check = _sync(cap, cfg)
    assert check.data == snap["sync"]
    live = snap["sync"]
    # cam2 is 5 ms behind the median of three: over the 4 ms tolerance.
    assert live["worst"] == "cam2" and live["skew_ms"] == pytest.approx(5.0, abs=0.1)
    assert live["cameras"]["cam2"]["dropped"] == 2 and live["cameras"]["cam0"]["dropped"] == 0
    assert live["cameras"]["cam0"]["jitter_ms"] == pytest.approx(0.14, abs=0.04)
    assert [(w["camera"], w["kind"]) for w in live["warnings"]] == [("cam2", "skew")]
    assert check.status == "fail" and "cam2 skew +5.00 ms is over the 4.0 ms tolerance" in check.detail
    msg = StatsMessage(**snap)
    assert msg.sync.cameras["cam2"].dropped == 2 and msg.sync.warnings[0].kind == "skew"
    assert type(msg.sync).model_validate_json(msg.sync.model_dump_json()) == msg.sync
    # Within the tolerance: no warning anywhere.
    ok = LoopStats(list(CAMS), sync_tolerance_ns=sync_tolerance_ns(cfg, 30.0))
    for fs in skewed_sets(60, late_ns=1 * MS):
        ok.synced(fs)
    assert ok.snapshot("box0")["sync"]["warnings"] == []


def test_a_sync_warning_is_in_status_and_the_journal(caplog):
    stats = LoopStats(list(CAMS), sync_tolerance_ns=4 * MS)
    for fs in skewed_sets(60, late_ns=6 * MS):
        stats.synced(fs)
        stats.arrived(fs.missing)
    snap = StatsMessage(**stats.snapshot("box0")).model_dump()
    line = status_line(snap, 3)
    assert line.endswith("; SYNC: cam2 skew +6.00 ms is over the 4.0 ms tolerance"), line
    assert "SYNC: cam2 skew +6.00 ms" in stats.line(snap)
    now = [0.0]
    journal = SyncLog(repeat_s=60.0, clock=lambda: now[0])
    with caplog.at_level("INFO", logger="appliance.service.daemon"):
        journal.update(snap["sync"])
        now[0] = 30.0
        journal.update(snap["sync"])             # still on: not a new line every second
        now[0] = 61.0
        journal.update(snap["sync"])             # still on a minute later: said again
        journal.update({"warnings": []})
    assert caplog.messages == ["sync: cam2 skew +6.00 ms is over the 4.0 ms tolerance"] * 2 + [
        "sync: camera cam2 back within the tolerance (skew)"]
    assert [r.levelname for r in caplog.records] == ["WARNING", "WARNING", "INFO"]


def test_the_running_loop_reports_a_late_camera():
    """The daemon's loop on the fake array with left3 30 ms late (software-synced cameras): the
    status message names it and its skew, over the half-frame tolerance of a simulated array."""
    from appliance.pipeline.loop import Pipeline

    cfg = parse_config({"detector": {"type": "oracle"},
                        "source": {"fake": {"clip_frames": 10, "fps": 20, "synced": False,
                                            "clock_offset_ms": {"left3": 30.0}}},
                        "zenoh": {"listen": [f"tcp/127.0.0.1:{_port()}"]},
                        "pipeline": {"warmup_frames": 2}})
    p = Pipeline(cfg)
    p.run(duration_s=2.0)
    sync = p.status().sync
    assert sync is not None and sync.tolerance_ms == pytest.approx(25.0)
    assert sync.worst == "left3" and sync.skew_ms == pytest.approx(30.0, abs=0.5)
    assert [(w.camera, w.kind) for w in sync.warnings] == [("left3", "skew")]
    assert sync.cameras["left0"].interval_ms == pytest.approx(50.0, abs=1.0)
