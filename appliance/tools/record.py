"""`appliance record`: the configured cameras to a session folder, for replay, tests and bug reports.

The session is drivers.record's layout (one MJPG video per camera,
timestamps.csv, session.json) with copies of the config and the calibration
it was taken with. When the config has no calibration file (the simulator's
exact rig) that rig is written out as ``calibration.toml``, so a replay never
depends on the simulator's defaults. ``replay.toml`` next to them is the same
config with ``source.type = "replay"`` pointing at the folder and every other
path made absolute: ``appliance run --config DIR/replay.toml`` replays it.
"""
from __future__ import annotations

import datetime as dt
import queue
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from appliance.config import ApplianceConfig
from appliance.errors import ApplianceError, DeviceError
from appliance.tomlfile import write_toml

NO_FRAME_TIMEOUT_S = 5.0       # no frame at all for this long: the cameras are not delivering
REPLAY_CONFIG = "replay.toml"
SIM_CALIBRATION = "calibration.toml"


@dataclass
class Recorded:
    """What a recording wrote."""

    directory: Path
    frame_sets: int
    frames: dict[str, int]
    seconds: float                  # capture time from the first to the last frame set
    empty: int                      # frame sets without any view (not written)
    replay_config: Path
    files: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def record(cfg: ApplianceConfig, config_path: str | Path, out: str | Path, duration_s: float | None = None,
           frames: int | None = None, overwrite: bool = False, source=None) -> Recorded:
    """Record until `duration_s` of capture time or `frames` frame sets, whichever comes first.

    source: an opened-on-demand CameraSource to use instead of the config's (tests).
    Ctrl-C ends the recording early and keeps what was taken.
    """
    from drivers.record import SessionWriter
    from drivers.source import SourceError

    from appliance.geometry.rig import save_rig
    from appliance.pipeline.build import build_rig, build_source

    if duration_s is None and frames is None:
        raise ApplianceError("record: give --duration S or --frames N (or both)")
    if (duration_s is not None and duration_s <= 0) or (frames is not None and frames < 1):
        raise ApplianceError("record: --duration must be > 0 and --frames >= 1")
    config_path, out = Path(config_path), Path(out)
    rig = build_rig(cfg)                # a broken calibration stops us before any recording
    if source is None:
        source, _ = build_source(cfg)
    notes = []
    with tempfile.TemporaryDirectory() as tmp:
        if cfg.calibration.file:
            calibration = cfg.resolve(cfg.calibration.file)
        else:
            calibration = Path(tmp) / SIM_CALIBRATION
            save_rig(rig, calibration, comment="The simulator's exact rig, written by `appliance record`.")
        try:
            source.open()
        except SourceError as exc:
            raise DeviceError(f"record: the cameras do not open: {exc}; run `appliance doctor`") from None
        try:
            writer = SessionWriter(out, source.describe(), config_path=config_path,
                                   calibration_path=calibration, overwrite=overwrite)
            writer.open()
        except SourceError as exc:
            source.close()
            raise DeviceError(f"record: {exc}") from None
        empty, first_ns, last_ns, taken = 0, None, None, 0
        behind = _Behind(writer)
        try:
            wall_limit = duration_s + NO_FRAME_TIMEOUT_S if duration_s else None
            t0 = last_frame = time.monotonic()
            while frames is None or taken < frames:
                now = time.monotonic()
                if now - last_frame > NO_FRAME_TIMEOUT_S or (wall_limit and now - t0 > wall_limit):
                    break
                fs = source.read(timeout_s=0.5)
                if fs is None:
                    if getattr(source, "finished", False):
                        notes.append("the source ended")
                        break
                    continue
                if all(f is None for f in fs.frames):
                    empty += 1
                    continue
                if first_ns is None:
                    first_ns = fs.capture_ns
                elif duration_s is not None and fs.capture_ns - first_ns >= duration_s * 1e9:
                    break
                behind.write(fs)
                taken += 1
                last_ns, last_frame = fs.capture_ns, time.monotonic()
        except KeyboardInterrupt:
            notes.append("stopped with Ctrl-C")
        except SourceError as exc:
            notes.append(f"the source failed: {exc}")
        finally:
            source.close()
            error = behind.finish()
            writer.close()
        if error is not None:
            raise DeviceError(f"record: writing {out} failed: {error}") from None
    if not writer.frame_sets:
        raise DeviceError(f"record: no frames from any camera in {NO_FRAME_TIMEOUT_S:g} s "
                          f"({out} holds an empty session); run `appliance doctor`")
    replay = _write_replay_config(cfg, config_path, out, calibration.name)
    if cfg.detector.type == "oracle":
        notes.append(f'{replay.name} uses detector.type = "onnx": the oracle needs the simulator')
    files = sorted(p.name for p in out.iterdir() if p.is_file())
    return Recorded(out, writer.frame_sets, dict(writer.frames), ((last_ns or 0) - (first_ns or 0)) / 1e9,
                    empty, replay, files, notes)


class _Behind:
    """SessionWriter.write on a thread of its own: encoding overlaps the next read (OpenCV drops the GIL).

    The queue is short (QUEUE_SETS): a disk or CPU that cannot keep up slows
    the reader, whose source then skips frames as it would for any slow reader.
    """

    QUEUE_SETS = 8

    def __init__(self, writer):
        self.writer = writer
        self.queue: queue.Queue = queue.Queue(maxsize=self.QUEUE_SETS)
        self.error: Exception | None = None
        self.thread = threading.Thread(target=self._run, name="record-writer", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while (fs := self.queue.get()) is not None:
            if self.error is None:
                try:
                    self.writer.write(fs)
                except Exception as exc:  # noqa: BLE001 - handed to the reader's thread
                    self.error = exc

    def write(self, fs) -> None:
        if self.error is not None:
            raise DeviceError(f"record: writing failed: {self.error}")
        self.queue.put(fs)

    def finish(self) -> Exception | None:
        """Write what is queued, stop the thread; the first write error, if any."""
        self.queue.put(None)
        self.thread.join()
        return self.error


# ---------------------------------------------------------------- the replay config

def replay_config(cfg: ApplianceConfig, calibration_name: str) -> dict:
    """The config as a dict that replays a session in its own folder (paths absolute, else relative to it)."""
    data = cfg.model_dump(mode="json", exclude_none=True)
    data["source"] = {"type": "replay", "replay": {"path": ".", "realtime": True, "loop": False}}
    data["calibration"]["file"] = calibration_name
    data["detector"]["model"] = str(cfg.resolve(cfg.detector.model))
    if data["detector"]["type"] == "oracle":
        data["detector"]["type"] = "onnx"       # the oracle reads the simulator, which a replay has not
    if data["render"]["background"] != "sim":
        data["render"]["background"] = str(cfg.resolve(cfg.render.background))
    return data


def _write_replay_config(cfg: ApplianceConfig, config_path: Path, out: Path, calibration_name: str) -> Path:
    name = REPLAY_CONFIG if config_path.name != REPLAY_CONFIG else "replay-session.toml"
    when = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    path = out / name
    write_toml(path, replay_config(cfg, calibration_name),
               f"Replays the session in this folder; written by `appliance record` at {when}\n"
               f"from {config_path.name} (copied here). Run: appliance run --config {out / name}\n")
    return path
