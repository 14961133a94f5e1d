"""appliance record: 1 s of the fake array to a session that replays frame for frame."""
from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from appliance.cli import main
from appliance.config import load_config
from appliance.tomlfile import dumps_toml
from appliance.tools.record import record, replay_config
from drivers.replay import ReplaySource, load_recording
from loopback import free_port

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def config_path(tmp_path: Path) -> Path:
    path = tmp_path / "box.toml"
    path.write_text(f'[source.fake]\nclip_frames = 10\n\n[detector]\ntype = "oracle"\n\n'
                    f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n')
    return path


class Spy:
    """A source that remembers what it delivered: (sequence, capture_ns per view); images of the first set."""

    def __init__(self, source):
        self.source, self.sets, self.first = source, [], None

    def open(self):
        self.source.open()

    def close(self):
        self.source.close()

    def describe(self):
        return self.source.describe()

    def read(self, timeout_s=1.0):
        fs = self.source.read(timeout_s)
        if fs is not None:
            self.sets.append((fs.sequence, [None if f is None else f.capture_ns for f in fs.frames]))
            self.first = self.first or fs
        return fs


@pytest.fixture
def session(tmp_path, config_path):
    from appliance.pipeline.build import build_source

    cfg = load_config(config_path)
    source, clip = build_source(cfg)
    spy = Spy(source)
    rec = record(cfg, config_path, tmp_path / "session", duration_s=1.0, source=spy)
    return rec, spy, clip


def test_one_second_replays_frame_for_frame(session, config_path):
    rec, spy, _ = session
    # 1 s at 30 fps: 30 (31 with the period's rounding) unless a slow machine made the array skip
    assert 10 <= rec.frame_sets <= 31
    assert rec.frame_sets == len(spy.sets) - 1      # the set at 1 s is read but not written
    assert 0.9 < rec.seconds < 1.0
    assert rec.frames == {f"left{i}": rec.frame_sets for i in range(5)}
    replay = ReplaySource(rec.directory, realtime=False)
    replay.open()
    got = list(replay)
    replay.close()
    assert [(fs.sequence, [f.capture_ns for f in fs.frames]) for fs in got] == spy.sets[:-1]
    assert [c.name for c in replay.describe()] == [f"left{i}" for i in range(5)]
    # the array's own JPEGs, stored as they came
    for a, b in zip(got[0].frames, spy.first.frames):
        assert a.jpeg == b.jpeg
        assert a.image.shape == b.image.shape == (480, 640, 3)
    meta = json.loads((rec.directory / "session.json").read_text())
    assert meta["complete"] and meta["frame_sets"] == rec.frame_sets
    assert (meta["config"], meta["calibration"]) == ("box.toml", "calibration.toml")


def test_the_config_and_calibration_used_are_there(session, config_path):
    from appliance.geometry.rig import load_rig
    from appliance.sim.rigs import sim_rig

    rec, _, _ = session
    assert (rec.directory / "box.toml").read_text() == config_path.read_text()
    rig = load_rig(rec.directory / "calibration.toml")      # the simulator's rig, written out
    exact = sim_rig(["left"])
    assert rig.names == exact.names and np.allclose(rig.P, exact.P)
    assert rec.files == ["box.toml", "calibration.toml", *(f"left{i}.mjpeg" for i in range(5)), "replay.toml",
                         "session.json", "timestamps.csv"]


def test_replay_config_runs_the_pipeline(session, monkeypatch):
    """The written replay.toml through the real pipeline; the oracle on the recorded sync_index stands in
    for the model (none in this tree), so the BPE proves frames, timestamps and calibration line up."""
    import appliance.pipeline.loop as pipeline_mod
    from appliance.sim.oracle import OracleStage

    rec, _, clip = session
    cfg = load_config(rec.replay_config)
    assert cfg.source.type == "replay" and cfg.resolve(cfg.source.replay.path) == rec.directory
    assert cfg.resolve(cfg.calibration.file) == rec.directory / "calibration.toml"
    monkeypatch.setattr(pipeline_mod, "build_detector", lambda cfg, clip_, rig=None: OracleStage(clip))
    pipe = pipeline_mod.Pipeline(cfg, realtime=False)
    pipe.run(duration_s=10.0)               # ends when the recording does
    snap = pipe.status().model_dump()
    assert not pipe.errors, pipe.errors
    assert snap["frames_in"] == rec.frame_sets
    assert snap["frames_processed"] >= 1
    assert snap["bpe_px"] is not None and snap["bpe_px"] < 0.5


def test_replay_config_round_trips_the_config(config_path):
    cfg = load_config(config_path)
    data = replay_config(cfg, "calibration.toml")
    assert tomllib.loads(dumps_toml(data)) == data
    assert data["detector"]["type"] == "onnx"       # the oracle needs the simulator
    assert Path(data["detector"]["model"]).is_absolute()


def test_replay_config_names_the_head_model_wherever_the_session_goes(tmp_path):
    cfg = load_config(REPO / "config" / "box-5cam.toml")
    data = replay_config(cfg, "calibration.toml")
    head = Path(data["detector"]["head_model"])
    assert head.is_absolute() and head.resolve() == (REPO / "models" / "easyvis-head.onnx").resolve()


def test_command_prints_what_it_wrote_and_refuses_an_existing_session(tmp_path, config_path, capsys):
    out = tmp_path / "s2"
    assert main(["record", "--config", str(config_path), "--out", str(out), "--frames", "5"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"wrote {out}: 5 frame sets over ")
    assert "frames per camera: left0 5, left1 5, left2 5, left3 5, left4 5" in text
    assert f"replay: appliance run --config {out / 'replay.toml'}" in text
    assert main(["record", "--config", str(config_path), "--out", str(out), "--frames", "5"]) == 2
    assert f"session {out} already exists" in capsys.readouterr().err
    assert main(["record", "--config", str(config_path), "--out", str(tmp_path / "s3")]) == 2
    assert "give --duration S or --frames N" in capsys.readouterr().err


# ---------------------------------------------------------------- a recorder killed, stopped, out of disk

def _recorder(config_path: Path, out: Path, *args: str, preexec=None) -> subprocess.Popen:
    from appliance.sim.clip import render_clip

    render_clip(load_config(config_path))      # the clip cache: the recorder starts in a second
    return subprocess.Popen([sys.executable, "-m", "appliance.cli", "record", "--config", str(config_path),
                             "--out", str(out), *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=preexec)


def _wait_for_sets(out: Path, n: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> int:
    """Until session.json (rewritten every second as it records) lists n frame sets."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        try:
            have = json.loads((out / "session.json").read_text())["frame_sets"]
        except (OSError, ValueError):
            have = 0
        if have >= n:
            return have
        time.sleep(0.1)
    raise AssertionError(f"no {n} frame sets in {out} (exit {proc.poll()}): {proc.stderr.read() if proc.poll() is not None else ''}")


def _replay_all(out: Path) -> list:
    src = ReplaySource(out, realtime=False)
    src.open()
    sets = list(src)
    src.close()
    assert sets and all(f.image is not None and f.image.shape == (480, 640, 3)
                        for fs in sets for f in fs.frames if f is not None)
    return sets


@pytest.mark.slow
def test_kill_9_mid_recording_loses_at_most_the_last_second(tmp_path, config_path):
    out = tmp_path / "killed"
    proc = _recorder(config_path, out, "--duration", "60")
    try:
        _wait_for_sets(out, 40, proc)
        time.sleep(0.7)
    finally:
        killed_ns = time.monotonic_ns()
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=20)
    assert proc.returncode == -signal.SIGKILL
    meta = json.loads((out / "session.json").read_text())
    assert meta["complete"] is False and meta["frame_sets"] >= 40
    assert not (out / "session.json.tmp").exists()
    rec = load_recording(out)
    # rows go to disk before the session.json that counts them: never fewer, at most one second more
    assert meta["frame_sets"] <= len(rec.sets) <= meta["frame_sets"] + 35
    sets = _replay_all(out)
    assert len(sets) == len(rec.sets)
    # the fake array stamps frames with this machine's monotonic clock: the last set kept was taken
    # at most a checkpoint (1 s) and the writer's queue before the kill
    assert killed_ns - sets[-1].capture_ns < 1.6e9, (killed_ns - sets[-1].capture_ns) / 1e9
    assert (out / "replay.toml").is_file()      # written at the start, not at the end


@pytest.mark.slow
def test_sigterm_closes_the_recording_cleanly(tmp_path, config_path):
    out = tmp_path / "stopped"
    proc = _recorder(config_path, out, "--duration", "60")
    try:
        _wait_for_sets(out, 30, proc)
    finally:
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    meta = json.loads((out / "session.json").read_text())
    assert meta["complete"] is True and meta["stopped"] == "stopped by SIGTERM"
    n = meta["frame_sets"]
    assert stdout.startswith(f"wrote {out}: {n} frame sets over ")
    assert "  note: stopped by SIGTERM\n" in stdout
    assert len(_replay_all(out)) == n


def _full_disk_line(out: Path, limit: str) -> re.Pattern:
    return re.compile(
        rf"appliance: error: record: stopped: writing (left[0-4]\.mjpeg|timestamps\.csv|session\.json) {limit}; "
        rf"(\d+) frame sets \(\d+\.\d s\) are kept and replay: appliance run --config "
        rf"{re.escape(str(out / 'replay.toml'))}\. Free space there, or record to another disk with --out\n")


def _check_cut_session(out: Path, stderr: str, line: re.Pattern) -> None:
    m = line.fullmatch(stderr)
    assert m, stderr
    assert not (out / "session.json.tmp").exists()
    meta = json.loads((out / "session.json").read_text())
    assert meta["complete"] is False and meta["frame_sets"] == int(m.group(2)) > 0
    assert len(_replay_all(out)) >= meta["frame_sets"]


@pytest.mark.slow
def test_a_full_disk_stops_with_one_line_and_keeps_the_session(tmp_path, config_path):
    """ENOSPC for real: a 6 MB tmpfs (about 2 s of five 640x480 views)."""
    small = tmp_path / "small"
    small.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(small)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root); test_a_file_size_limit_... covers EFBIG")
    try:
        out = small / "session"
        proc = _recorder(config_path, out, "--duration", "60", "--reserve-mb", "0")
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 2
        _check_cut_session(out, stderr, _full_disk_line(out, re.escape(f"filled the disk holding {out} "
                                                                        f"(No space left on device)")))
        # free space is looked at before the start: 2 s of five cameras do not fit in what is left
        proc = _recorder(config_path, small / "again", "--duration", "2")
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 2
        assert re.fullmatch(rf"appliance: error: record: the disk holding {re.escape(str(small / 'again'))} has "
                            rf"\d+ MB free; 2 s of 5 cameras take about 18 MB and 200 MB are kept free "
                            rf"\(--reserve-mb\)\. Free space there, record to another disk with --out, or "
                            rf"record less\n", stderr), stderr
        assert not (small / "again").exists()
    finally:
        subprocess.run(["umount", str(small)], check=False)


@pytest.mark.slow
def test_a_file_size_limit_stops_with_one_line_and_keeps_the_session(tmp_path, config_path):
    """EFBIG through RLIMIT_FSIZE (`ulimit -f`), for where no tmpfs can be mounted."""
    out = tmp_path / "limited"

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (3_000_000, 3_000_000))

    proc = _recorder(config_path, out, "--duration", "60", "--reserve-mb", "0", preexec=limit)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    _check_cut_session(out, stderr, _full_disk_line(out, re.escape("reached the file-size limit (File too large)")))
