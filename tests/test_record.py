"""appliance record: 1 s of the fake array to a session that replays frame for frame."""
from __future__ import annotations

import json
import socket
import tomllib
from pathlib import Path

import numpy as np
import pytest

from appliance.cli import main
from appliance.config import load_config
from appliance.tomlfile import dumps_toml
from appliance.tools.record import record, replay_config
from drivers.replay import ReplaySource


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    # MJPG at quality 95 of what the array delivered
    for a, b in zip(got[0].frames, spy.first.frames):
        assert a.image.shape == b.image.shape == (480, 640, 3)
        assert np.abs(a.image.astype(int) - b.image.astype(int)).mean() < 3.0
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
    assert rec.files == ["box.toml", "calibration.toml", *(f"left{i}.avi" for i in range(5)), "replay.toml",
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
