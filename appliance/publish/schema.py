"""Messages on the wire (Zenoh), versioned pydantic models.

Key space per box (``<p>`` = zenoh.prefix, default "easyvis"; ``<box>`` = box name):
  <p>/<box>/view/<name>   JPEG of a rendered viewpoint; attachment = FrameMeta JSON
  <p>/<box>/pose          PoseMessage JSON (express, higher priority)
  <p>/<box>/stats         StatsMessage JSON, once a second
  <p>/<box>/status        queryable: StatsMessage JSON on request
  <p>/<box>/control       ControlMessage JSON from a display (moves a viewpoint)
  <p>/<box>/alive         liveliness token while the daemon runs
  <p>/<box>/display/<id>  liveliness token of each display (appliance watch), counted by doctor
"""
from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

SCHEMA_VERSION = 3  # 2: ToolPose.port_mm; 3: StatsMessage.controls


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
