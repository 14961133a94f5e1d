"""Camera sources and the simulated box trainer."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from appliance.config.base import Strict
from appliance.config.board import Board


class FakeSource(Strict):
    """The simulated trocar array(s): pre-rendered clip replayed at a frame rate."""

    fps: float = Field(30.0, gt=0, le=240, description=(
        "frame sets a second the array delivers; 30, a USB micro-camera's rate"))
    clip_frames: int = Field(90, ge=1, le=3000, description=(
        "frame sets of the clip rendered ahead at start and replayed (3 s at 30 fps)"))
    replay: Literal["bounce", "wrap"] = Field("bounce", description=(
        "bounce: the clip plays forward, then back, so a tool moves on as a hand would; wrap: "
        "from its last frame to its first, where the tool jumps and the tracker loses it"))
    synced: bool = Field(True, description=(
        "hardware-synced: all views share one exposure time; false: each camera's clock offset "
        "and jitter apply"))
    clock_offset_ms: dict[str, float] = Field({}, description=(
        "per camera name, ms added to its timestamps (with synced = false), to test the software sync"))
    jitter_ms: float = Field(0.0, ge=0, description=(
        "random timestamp jitter per frame, ms (with synced = false); 0: none"))
    drop_rate: float = Field(0.0, ge=0, le=1, description=(
        "fraction of frames each camera drops at random, to test missing views; 0: none"))
    seed: int = Field(0, description="seed of the jitter and drops, so a test run repeats")
    stalled_file: str = Field("", description=(
        "a file naming cameras (one a line) that deliver nothing while listed, read again when it "
        "changes: views that vanish and come back, for fault tests and bench/chaos_soak.py"))


class UsbArray(Strict):
    """A trocar array as USB sees it (for the hardware trigger and doctor)."""

    name: str = Field(..., description="the array's name in doctor's checks (`usb.<name>`)")
    vid: int = Field(0x1D6B, ge=0, le=0xFFFF, description=(
        "the array's USB vendor id (`lsusb`); the default is the Linux Foundation's 0x1d6b"))
    pid: int = Field(0x0104, ge=0, le=0xFFFF, description=(
        "the array's USB product id; the default 0x0104 is a composite gadget's"))
    serial: str = Field("", description=(
        "the array's USB serial, to tell two arrays of one kind apart; empty: any"))


class V4L2Camera(Strict):
    """One camera slot mapped by stable identity: serial or USB port path."""

    name: str = Field(..., description=(
        "the camera slot's name, the one the rig file's camera has (e.g. cam0)"))
    serial: str = Field("", description=(
        "the camera's USB serial (`appliance doctor` lists them): a stable identity, never /dev/videoN order"))
    port: str = Field("", description=(
        "the USB port path (sysfs devpath, e.g. \"1-2.3\"), used when the serial is empty or repeats"))
    device: str = Field("", description=(
        "an explicit /dev path (e.g. /dev/easyvis/array0/cam3, from the udev rules); overrides both"))


class V4L2Source(Strict):
    cameras: list[V4L2Camera] = Field([], description=(
        "the camera slots, in view order, each matched by serial or USB port"))
    arrays: list[UsbArray] = Field([], description=(
        "the trocar arrays' own USB devices (for the hardware trigger and doctor)"))
    fourcc: Literal["MJPG", "YUYV"] = Field("MJPG", description=(
        "pixel format asked of the cameras; MJPG, so five 640x480 streams fit one USB 2 bus"))
    width: int = Field(640, gt=0, description="frame width asked of the cameras, px")
    height: int = Field(480, gt=0, description="frame height asked of the cameras, px")
    fps: float = Field(30.0, gt=0, description="frame rate asked of the cameras")
    exposure: float | None = Field(None, description=(
        "manual exposure, us (sent in UVC's 100 us units); unset: the cameras' auto exposure"))
    gain: float | None = Field(None, description=(
        "manual gain in the driver's raw units; unset: the cameras' own"))
    sync: Literal["hardware", "software"] = Field("software", description=(
        "how frames form a frame set: hardware, by the driver's frame sequence under the arrays' "
        "common trigger (started over USB from `arrays`, which it needs); software, by the "
        "driver's buffer timestamp, which any USB camera allows"))
    sync_tolerance_ms: float = Field(8.0, gt=0, description=(
        "software sync: frames within this of each other are one frame set, ms; about a quarter "
        "of a 30 fps frame interval. hardware: a frame further than this from its set's other "
        "views is taken out of it. Both: a camera's skew or drift over it is a warning in the "
        "journal, STATUS= and doctor"))
    backend: Literal["ioctl", "opencv"] = Field("ioctl", description=(
        "how frames are read: ioctl, V4L2's own buffers (the driver's frame sequence and "
        "timestamp; MJPEG decoded only when used); opencv, OpenCV's capture, which hides both "
        "(sequence guessed from the timestamps): a fallback for a camera the first fails on"))
    sysfs_root: str = Field("/sys", description=(
        "where sysfs is mounted, read to match cameras to slots; changed only by tests"))
    reopen_max_s: float = Field(5.0, gt=0, le=300, description=(
        "longest wait between two tries to open a camera that is missing or was lost (the wait "
        "starts at 0.5 s and doubles); each try looks the camera up again by serial or port"))


class ReplaySource(Strict):
    path: str = Field("", description=(
        "a folder written by `appliance record`, relative to the config's folder"))
    realtime: bool = Field(True, description=(
        "replay at the recorded rate, as the cameras delivered it; false: as fast as it decodes"))
    loop: bool = Field(False, description="start again from the first frame set at the end")


class Source(Strict):
    type: Literal["fake", "v4l2", "replay"] = Field("fake", description=(
        "where the frame sets come from: fake (the simulated box, the default so the appliance runs "
        "anywhere), v4l2 (USB cameras) or replay (a recording)"))
    fake: FakeSource = Field(FakeSource(), description=(
        "the simulated trocar array(s): a pre-rendered clip replayed at a frame rate"))
    v4l2: V4L2Source = Field(V4L2Source(), description=(
        "USB (UVC) cameras through V4L2, each camera slot matched by serial or USB port"))
    replay: ReplaySource = Field(ReplaySource(), description=(
        "a recording made by `appliance record`, replayed as a camera source"))


class Sim(Strict):
    """The synthetic box trainer that stands in for hardware."""

    arrays: list[Literal["left", "right"]] = Field(["left"], description=(
        "the simulated trocar arrays of five cameras each, by port; one array by default"))
    width: int = Field(640, ge=64, le=4096, description=(
        "simulated camera image width, px; 640x480, the USB cameras' size"))
    height: int = Field(480, ge=48, le=4096, description="simulated camera image height, px")
    fov_deg: float = Field(80.0, gt=10, lt=150, description=(
        "simulated cameras' horizontal field of view, deg (a micro-camera's wide lens)"))
    marker: bool = Field(False, description=(
        "draw the paper's coloured labelling band on the shaft; off: a plain shaft"))
    seed: int = Field(0, description="seed of the simulated task's motion, so a clip repeats")
    graspers: int = Field(1, ge=1, le=2, description=(
        "graspers in the clip: 1, or 2 (a second bean drop from the other port, half a cycle behind)"))


class Calibration(Strict):
    """Rig file (ours, anipose or caliscope); empty = the simulator's exact rig."""

    file: str = Field("", description=(
        "the rig TOML (ours, anipose or caliscope), relative to the config's folder; empty: the "
        "simulator's exact rig"))
    max_age_days: float = Field(90.0, gt=0, description=(
        "`appliance doctor` warns when the calibration is older than this, days; a rig drifts "
        "as the box is handled"))
    board: Board = Field(Board(), description="the printed board `appliance calibrate` looks for")
