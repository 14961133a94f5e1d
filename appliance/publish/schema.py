"""Messages on the wire (Zenoh), versioned pydantic models.

Key space per box (``<p>`` = zenoh.prefix, default "easyvis"; ``<box>`` = box name):
  <p>/<box>/view/<name>   JPEG of a rendered viewpoint; attachment = FrameMeta JSON
  <p>/<box>/pose          PoseMessage JSON (express, higher priority)
  <p>/<box>/stats         StatsMessage JSON, once a second
  <p>/<box>/status        queryable: StatsMessage JSON on request
  <p>/<box>/control       ControlMessage JSON from a display (moves a viewpoint)
  <p>/<box>/alive         liveliness token while the daemon runs
  <p>/<box>/display/<id>  liveliness token of each display (appliance watch), counted by doctor
  <p>/<box>/session       SessionMessage JSON: a training session's running score (appliance/score/)
  <p>/<box>/session/control  SessionControl JSON: start or stop a session
  <p>/<box>/background/capture  queryable: a BackgroundRequest in, BackgroundStatus JSON out (or
                          an error reply saying why not): capture the background while the loop runs
"""
from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

SCHEMA_VERSION = 5  # 2: ToolPose.port_mm; 3: StatsMessage.controls; 4: StatsMessage.sync;
                    # 5: StatsMessage.background


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FrameMeta(_Msg):
    """Travels as the attachment of every view sample."""

    v: int = SCHEMA_VERSION
    seq: int
    capture_ns: int           # monotonic capture time of the frame set
    publish_ns: int           # monotonic time of publication (same host clock)
    view: str
    width: int
    height: int


class ToolPose(_Msg):
    track_id: int
    keypoints_mm: list[list[float] | None]   # jaw_a, jaw_b, wrist, shaft; None = not reconstructed
    views_used: list[list[str]]              # per keypoint, the cameras it was solved from
    bpe_px: list[float | None]               # per keypoint mean back-projection error
    shaft_direction: list[float] | None      # unit vector shaft -> wrist (paper's u)
    jaw_angle_deg: float | None
    held: bool = False                       # true: last pose held through a dropout
    port_mm: list[float] | None = None       # the trocar port the shaft direction came from, if fixed


class BeanPose(_Msg):
    track_id: int
    position_mm: list[float]
    views_used: list[str]
    bpe_px: float | None


class PoseMessage(_Msg):
    v: int = SCHEMA_VERSION
    box: str
    seq: int
    capture_ns: int
    tools: list[ToolPose]
    beans: list[BeanPose]
    bpe_px: float | None = None              # BPE_PD of this frame set


class StageStats(_Msg):
    median_ms: float
    p99_ms: float


class CameraSyncStats(_Msg):
    """One camera's sync over the last frame sets (drivers.sync_meter.CameraSync; ms, None: not
    measurable): median and p95 of its offset from its set's reference time, how far that
    moved across the window, its frame interval's median and standard deviation, the frames
    of its own sequence that reached no frame set since start, and the sets of the window it
    was missing from though its frame came (in a set apart: out of sync)."""

    frames: int
    skew_ms: float | None
    skew_p95_ms: float | None
    drift_ms: float | None
    interval_ms: float | None
    jitter_ms: float | None
    dropped: int
    split: int = 0                           # sets it missed in the window though it delivered


class SyncWarningMsg(_Msg):
    camera: str
    kind: str        # skew, skew_p95, drift, split, out_of_tolerance, slips
    text: str


class SyncReport(_Msg):
    """The source's sync, as `appliance doctor`'s sync line computes it (drivers.sync_meter.SyncMeter)."""

    tolerance_ms: float
    span_s: float                            # capture time the window covers
    worst: str | None                        # the camera with the largest median skew
    skew_ms: float | None
    skew_p95_ms: float | None
    cameras: dict[str, CameraSyncStats]
    # the source's own counters per camera since start (V4L2: driver_dropped, corrupt, late;
    # with the trigger out_of_tolerance, slips)
    counts: dict[str, dict[str, int]] = {}
    warnings: list[SyncWarningMsg] = []      # over the tolerance now: journal and STATUS= too


class BackgroundStatus(_Msg):
    """Where a background capture of the running daemon stands (``pipeline/background_refresh.py``):
    idle (none asked since start), collecting frame sets from the loop, reconstructing (a
    low-priority process), swapping (written; waiting for the render thread to draw it), done
    (drawn), failed (``text`` says why; the previous background stays)."""

    state: Literal["idle", "collecting", "reconstructing", "swapping", "done", "failed"] = "idle"
    text: str = ""                           # the last progress line, or the error
    frames: int = 0                          # frame sets taken so far
    frames_wanted: int = 0
    tools_out: bool = False                  # true: taken as they came, no tool masked
    elapsed_s: float | None = None           # since it was asked (for the last one: how long it took)
    seconds: dict[str, float] = {}           # collect, reconstruct, write: how long each took
    triangles: int = 0                       # of the new mesh
    path: str = ""                           # the file written (its predecessor kept as <path>.prev)
    refreshes: int = 0                       # captures drawn since start
    failures: int = 0                        # captures failed since start


class StatsMessage(_Msg):
    v: int = SCHEMA_VERSION
    box: str
    uptime_s: float
    frames_in: int
    frames_processed: int
    frames_dropped: int
    deadline_misses: int
    degrade_level: int
    fps: float
    latency: StageStats                      # capture -> publish
    stages: dict[str, StageStats]
    bpe_px: float | None
    views_missing: dict[str, int]            # per camera, frame sets it was missing from
    provider: str = ""
    views_unwatched: int = 0                 # views not rendered since start: nobody subscribed (render.only_watched)
    # detect passes since start: "full" (every view whole), "windows" (tracker-guided)
    detector_passes: dict[str, int] = {}
    # control messages since start: "applied", and those refused: "invalid" (not a valid
    # ControlMessage), "refused" (out of the box, beyond max_viewpoints), "rate_limited"
    controls: dict[str, int] = {}
    note: str = ""
    frames_empty: int = 0                    # frame sets with no view at all (not processed)
    views_now: int | None = None             # views in the newest frame set (0: none came)
    missing_now: list[str] = []              # cameras missing from it
    no_views_s: float | None = None          # how long no view has come; None while views come
    sync: SyncReport | None = None           # per-camera skew, drift, interval jitter, drops
    # the viewpoints rendered now, by name: eye and target (mm, rig frame), fov_deg; what a
    # display's drag moved shows here once the daemon has applied it
    viewpoints: dict[str, dict[str, list[float] | float]] = {}
    background: BackgroundStatus | None = None   # the last background capture asked of the daemon


CONTROL_MAX_MM = 100_000.0      # no box is 100 m across; the daemon bounds eye and target far tighter
CONTROL_MIN_LOOK_MM = 1.0       # eye and target closer than this give no direction to look in


class ControlMessage(_Msg):
    """Move (or add) a virtual viewpoint at run time.

    Whatever a display sends, a message that validates here gives a camera that can be built:
    finite numbers only (NaN, inf and 1e309, which JSON parsing turns into inf, are refused),
    eye and target apart, a field of view a pinhole can have, a name that is one Zenoh key
    chunk and no other view's (``overlay-<camera>`` is the back-projection's). The daemon also
    bounds eye and target to the box (``render.viewpoint_margin_mm``) and the number of
    viewpoints (``render.max_viewpoints``).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    v: int = SCHEMA_VERSION
    action: Literal["set_viewpoint"] = "set_viewpoint"
    name: str = Field(pattern=r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,31}$")
    eye: tuple[float, float, float]
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fov_deg: float = Field(60.0, gt=5, lt=170)

    @field_validator("eye", "target")
    @classmethod
    def _bounded(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(abs(x) > CONTROL_MAX_MM for x in v):
            raise ValueError(f"coordinates beyond {CONTROL_MAX_MM:.0f} mm")
        return v

    @field_validator("name")
    @classmethod
    def _not_an_overlay(cls, v: str) -> str:
        if v.startswith("overlay-"):
            raise ValueError("names overlay-<camera> are the back-projection views'")
        return v

    @model_validator(mode="after")
    def _eye_off_target(self) -> "ControlMessage":
        if math.dist(self.eye, self.target) < CONTROL_MIN_LOOK_MM:
            raise ValueError(f"eye {list(self.eye)} and target {list(self.target)} are less than "
                             f"{CONTROL_MIN_LOOK_MM:g} mm apart: no direction to look in")
        return self


BACKGROUND_MAX_FRAMES = 50     # frame sets kept (as their JPEGs) until the capture has them all


class BackgroundRequest(_Msg):
    """Capture the background again while the loop runs, asked on ``<p>/<box>/background/capture``
    (a query: the reply is the BackgroundStatus it started with, or an error that says why not).
    Unset numbers are the config's ``background.frames`` and ``background.spacing_s``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    v: int = SCHEMA_VERSION
    op: Literal["background_capture"] = "background_capture"
    frames: int | None = Field(None, ge=1, le=BACKGROUND_MAX_FRAMES)
    spacing_s: float | None = Field(None, ge=0, le=10)
    # true: the graspers are withdrawn and the frames are taken as they come; false: the tools
    # the loop detected and reconstructed in each frame set are masked out
    tools_out: bool = False


# -- training sessions (appliance/score/, docs/scoring.md) ------------------------------------
# Versioned on their own: a session message changes when scoring does, not when poses do.
SESSION_SCHEMA_VERSION = 1
SESSION_ID = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,99}$"     # a folder name under the state directory


class SessionControl(_Msg):
    """Start or stop a training session, on ``<p>/<box>/session/control``. A start while a
    session runs stops that one first (its summary is written)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    v: int = SESSION_SCHEMA_VERSION
    action: Literal["start", "stop"]
    trainee: str = Field("", max_length=64)
    task: str = Field("bean-drop", max_length=64)
    session_id: str = Field("", pattern=r"^$|" + SESSION_ID)   # empty: the daemon names it


class SessionEvent(_Msg):
    """One task event. ``t_s`` is seconds since the session started: for a placement or a drop,
    when the bean left the jaws; ``confirmed_s`` when its outcome was known (at rest, or not
    seen again within score.settle_s). ``seen`` false: inferred, not seen (a bean hidden by a
    cup's wall, or lost out of view)."""

    t_s: float
    kind: Literal["picked_up", "placed", "dropped", "lost"]   # lost: let go out of view, outcome unseen
    tool: str
    bean: int                                 # the bean's track id when it was picked up
    position_mm: list[float] | None = None    # where it lay, was let go, or came to rest
    cup: int | None = None                    # placed: the cup; picked_up: the cup it came out of
    seen: bool = True
    confirmed_s: float | None = None


class ToolMetrics(_Msg):
    """Motion metrics of one tool (its jaw tips' midpoint) over the session so far. None: not
    measurable (no transfer, too few samples)."""

    tool: str                                 # "port<i>" (reconstruct.ports[i]) or "track<id>"
    port_mm: list[float] | None = None
    samples: int
    time_in_view_s: float
    time_out_of_view_s: float
    path_length_mm: float
    mean_speed_mm_s: float | None
    peak_speed_mm_s: float | None
    idle_time_s: float
    depth_path_mm: float                      # path along the shaft axis (depth perception)
    working_volume_cm3: float                 # axis-aligned box around the tip's path
    transfers: int                            # picked up and let go
    economy_of_motion: float | None           # straight line / path, pick-up to let-go (ours)
    path_per_bean_mm: float | None            # path length per bean placed by this tool
    normalised_jerk: float | None             # median over transfers of T^5/L^2 * integral |jerk|^2
    placed: int
    dropped: int


class BimanualMetrics(_Msg):
    """Both tools together, over the time both were in view."""

    tools: list[str]
    common_time_s: float
    speed_correlation: float | None           # Pearson r of the two tip speeds (Hofstad 2013)
    simultaneous_motion_s: float              # both above score.idle_speed_mm_s
    path_share: list[float]                   # each tool's share of the summed path length
    path_difference_mm: float                 # first tool's path minus the second's


class SessionMessage(_Msg):
    """A session's state and score. Published once per score.publish_interval_s while it runs
    and at each event, once more when it stops; the summary file is the stopped message."""

    v: int = SESSION_SCHEMA_VERSION
    box: str
    state: Literal["running", "stopped"]
    session_id: str
    trainee: str
    task: str
    started_utc: str                          # ISO 8601
    elapsed_s: float
    beans_placed: int                         # placements less beans taken back out of a cup
    placements: int
    drops: int
    drops_out_of_view: int
    lost: int = 0                             # let go out of the appliance's view: outcome not seen
    last_placement_s: float | None
    events: list[SessionEvent]
    tools: list[ToolMetrics]
    bimanual: BimanualMetrics | None = None
    lowpass_hz: float
    summary_dir: str = ""                     # stopped: where the summary files are
    note: str = ""
