"""Camera sources and the simulated box trainer."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from appliance.config.base import Strict
from appliance.config.board import Board


class FakeSource(Strict):
    """The simulated trocar array(s): pre-rendered clip replayed at a frame rate."""

    fps: float = Field(30.0, gt=0, le=240)
    clip_frames: int = Field(90, ge=1, le=3000, description="frame sets rendered ahead and looped")
    # "bounce": the clip plays forward, then back, so a tool moves on as a hand would; "wrap":
    # from its last frame back to its first, where the tool jumps (the tracker loses it and every
    # view has a full pass: at 20 frame sets/s with the 90-frame clip, every 3 s)
    replay: Literal["bounce", "wrap"] = "bounce"
    synced: bool = True                   # hardware-synced: all views share one exposure time
    clock_offset_ms: dict[str, float] = {}  # per camera, added to its timestamps
    jitter_ms: float = Field(0.0, ge=0)
    drop_rate: float = Field(0.0, ge=0, le=1)
    seed: int = 0


class UsbArray(Strict):
    """A trocar array as USB sees it (for the hardware trigger and doctor)."""

    name: str
    vid: int = Field(0x1D6B, ge=0, le=0xFFFF)
    pid: int = Field(0x0104, ge=0, le=0xFFFF)
    serial: str = ""


class V4L2Camera(Strict):
    """One camera slot mapped by stable identity: serial or USB port path."""

    name: str
    serial: str = ""
    port: str = ""          # e.g. "1-2.3" (sysfs devpath), used when serials repeat
    device: str = ""        # explicit /dev path (e.g. /dev/easyvis/array0/cam3) overrides both


class V4L2Source(Strict):
    cameras: list[V4L2Camera] = []
    arrays: list[UsbArray] = []
    fourcc: Literal["MJPG", "YUYV"] = "MJPG"
    width: int = Field(640, gt=0)
    height: int = Field(480, gt=0)
    fps: float = Field(30.0, gt=0)
    exposure: float | None = None
    gain: float | None = None
    sync: Literal["hardware", "software"] = "software"
    sync_tolerance_ms: float = Field(8.0, gt=0)
    sysfs_root: str = "/sys"


class ReplaySource(Strict):
    path: str = ""
    realtime: bool = True
    loop: bool = False


class Source(Strict):
    type: Literal["fake", "v4l2", "replay"] = "fake"
    fake: FakeSource = FakeSource()
    v4l2: V4L2Source = V4L2Source()
    replay: ReplaySource = ReplaySource()


class Sim(Strict):
    """The synthetic box trainer that stands in for hardware."""

    arrays: list[Literal["left", "right"]] = ["left"]
    width: int = Field(640, ge=64, le=4096)
    height: int = Field(480, ge=48, le=4096)
    fov_deg: float = Field(80.0, gt=10, lt=150)
    marker: bool = False    # the paper's coloured labelling band on the shaft
    seed: int = 0
    # graspers in the clip: 1, or 2 (a second bean drop from the other port, half a cycle behind)
    graspers: int = Field(1, ge=1, le=2)


class Calibration(Strict):
    """Rig file (ours, anipose or caliscope); empty = the simulator's exact rig."""

    file: str = ""
    max_age_days: float = Field(90.0, gt=0)
    board: Board = Board()  # the board `appliance calibrate` looks for
