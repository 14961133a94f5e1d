"""`appliance record`: the configured cameras to a session folder, for replay, tests and bug reports.

The session is drivers.record's layout (the JPEGs of each camera in one
file, timestamps.csv, session.json; crash-safe: what is written replays) with copies of the config and the calibration
it was taken with. When the config has no calibration file (the simulator's
exact rig) that rig is written out as ``calibration.toml``, so a replay never
depends on the simulator's defaults. ``replay.toml`` next to them is the same
config with ``source.type = "replay"`` pointing at the folder and every other
path made absolute: ``appliance run --config DIR/replay.toml`` replays it.
"""
from __future__ import annotations

import datetime as dt
import errno
import queue
import shutil
import signal
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from appliance.config import ApplianceConfig
from appliance.errors import ApplianceError, DeviceError
from appliance.tomlfile import write_toml

NO_FRAME_TIMEOUT_S = 5.0       # no frame at all for this long: the cameras are not delivering
RESERVE_MB = 200.0             # kept free on the session's disk: the OS and the journal need room too
JPEG_BYTES_PER_PX = 0.2        # a 640x480 frame at JPEG quality 85-95 is 50-60 kB: for the space estimate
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
           frames: int | None = None, overwrite: bool = False, source=None,
           reserve_mb: float = RESERVE_MB) -> Recorded:
    """Record until `duration_s` of capture time or `frames` frame sets, whichever comes first.

    source: an opened-on-demand CameraSource to use instead of the config's (tests).
    Ctrl-C or SIGTERM ends the recording early and keeps what was taken (closed, complete);
    a kill -9 loses at most the last second (drivers.record's checkpoints). reserve_mb: the
    space kept free on the session's disk: the recording does not start without it (plus an
    estimate of what --duration/--frames takes) and stops when it is reached; 0 for no checks.
    A full disk stops it with one DeviceError line; the session up to then replays.
    """
    from drivers.record import DiskFull, SessionWriter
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
        source, _ = build_source(cfg, strict=True)
    if reserve_mb > 0:
        _check_space(out, source.describe(), duration_s, frames, reserve_mb)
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
            # now, not at the end: a disk that fills up must not cost the session its replay config
            replay = _write_replay_config(cfg, config_path, out, calibration.name)
        except (SourceError, OSError) as exc:
            source.close()
            if isinstance(exc, OSError):
                exc = f"cannot write {exc.filename or out}: {exc.strerror}"
            raise DeviceError(f"record: {exc}; free space there or choose another folder with --out") from None
        empty, first_ns, last_ns, taken = 0, None, None, 0
        behind = _Behind(writer)
        stop = _Stop()
        try:
            wall_limit = duration_s + NO_FRAME_TIMEOUT_S if duration_s else None
            t0 = last_frame = next_space = time.monotonic()
            while (frames is None or taken < frames) and not stop.signal and behind.error is None:
                now = time.monotonic()
                if now - last_frame > NO_FRAME_TIMEOUT_S or (wall_limit and now - t0 > wall_limit):
                    break
                if reserve_mb > 0 and now >= next_space:
                    next_space = now + 1.0
                    left_mb = _free_mb(out)
                    if left_mb < reserve_mb:
                        stop.low_space = left_mb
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
            stop.signal = stop.signal or "SIGINT"
        except SourceError as exc:
            notes.append(f"the source failed: {exc}")
        finally:
            stop.restore()
            source.close()
            error = behind.finish()
            if stop.signal:
                notes.append(f"stopped by {stop.signal}")
            writer.stopped = notes[-1] if notes else ""
            writer.close()
        kept = (f"{writer.frame_sets} frame sets ({writer.seconds:.1f} s) are kept and replay: "
                f"appliance run --config {replay}")
        if isinstance(error, DiskFull):
            what = ("reached the file-size limit" if error.errno == errno.EFBIG
                    else f"filled the disk holding {out}")
            raise DeviceError(f"record: stopped: writing {error.file} {what} ({error.reason}); {kept}. "
                              f"Free space there, or record to another disk with --out") from None
        if error is not None:
            raise DeviceError(f"record: writing {out} failed: {error}; {kept}") from None
        if stop.low_space is not None:
            raise DeviceError(f"record: stopped: {stop.low_space:.0f} MB left on the disk holding {out} "
                              f"(--reserve-mb {reserve_mb:g}); {kept}. Free space there, or record to "
                              f"another disk with --out")
    if not writer.frame_sets:
        raise DeviceError(f"record: no frames from any camera in {NO_FRAME_TIMEOUT_S:g} s "
                          f"({out} holds an empty session); run `appliance doctor`")
    if cfg.detector.type == "oracle":
        notes.append(f'{replay.name} uses detector.type = "onnx": the oracle needs the simulator')
    files = sorted(p.name for p in out.iterdir() if p.is_file())
    return Recorded(out, writer.frame_sets, dict(writer.frames), ((last_ns or 0) - (first_ns or 0)) / 1e9,
                    empty, replay, files, notes)


class _Stop:
    """SIGTERM (systemd stopping, `kill`) ends the recording like Ctrl-C: closed and complete."""

    def __init__(self):
        self.signal = ""
        self.low_space: float | None = None
        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGTERM, self._on)

    def _on(self, signum, _frame) -> None:
        self.signal = signal.Signals(signum).name

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
            self._old = None


def _existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists():
        path = path.parent
    return path


def _free_mb(path: Path) -> float:
    return shutil.disk_usage(_existing(path)).free / 1e6


def _check_space(out: Path, cameras, duration_s: float | None, frames: int | None, reserve_mb: float) -> None:
    """DeviceError before anything is written when the disk cannot take the recording and the reserve."""
    fps = max((c.fps for c in cameras), default=30.0) or 30.0
    seconds = min(x for x in (duration_s, frames / fps if frames else None) if x is not None)
    need_mb = seconds * sum(c.fps * c.width * c.height * JPEG_BYTES_PER_PX for c in cameras) / 1e6
    free_mb = _free_mb(out)
    if free_mb < need_mb + reserve_mb:
        raise DeviceError(f"record: the disk holding {out} has {free_mb:.0f} MB free; {seconds:g} s of "
                          f"{len(cameras)} cameras take about {need_mb:.0f} MB and {reserve_mb:g} MB are kept "
                          f"free (--reserve-mb). Free space there, record to another disk with --out, "
                          f"or record less")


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
        if self.error is None:      # after an error the reader stops at its next look at .error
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
    if cfg.detector.head_model:      # a relative path would be read from the session folder
        data["detector"]["head_model"] = str(cfg.resolve(cfg.detector.head_model))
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
