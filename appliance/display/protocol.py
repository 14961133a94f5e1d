"""What the page and the gateway say to each other over the WebSocket.

Browser -> gateway: JSON text messages, one object each, checked here before anything is
done with them (a browser is hostile input: size, JSON shape, finite numbers, bounds).

  {"type": "hello", "token": "...", "box": "box0", "views": ["side"] | null}
  {"type": "watch", "box": "box0", "views": null}            switch box (or views)
  {"type": "auth", "token": "..."}                            become operator
  {"type": "ack", "id": 17, "draw_ms": 3.2}                   frame id drawn, receipt -> drawn
  {"type": "orbit", "box": "box0", "view": "side", "d_azimuth_deg": -3, "d_elevation_deg": 1}
  {"type": "zoom", "box": "box0", "view": "side", "factor": 0.9}
  {"type": "reset", "box": "box0", "view": "side"}

Gateway -> browser: JSON text (``hello``, ``boxes``, ``views``, ``pose``, ``stats``,
``session`` (:mod:`.session_feed`), ``viewpoint``, ``error``) and binary frames: a 4-byte
big-endian header length, a JSON header (``id``, ``box``, ``view``, ``seq``, ``dropped``),
then the JPEG as published.
"""
from __future__ import annotations

import json
import math
import re
import struct
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from appliance.publish.schema import PoseMessage, StatsMessage

MAX_MESSAGE_BYTES = 2048          # the largest a well-formed page message is: a few hundred bytes
NAME = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}$"   # a box or view name: one Zenoh key chunk
_NAME_RE = re.compile(NAME)


class ProtocolError(ValueError):
    """A browser message that is refused; the text is sent back to the page as it is."""


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)


Name = Annotated[str, Field(pattern=NAME)]
Token = Annotated[str, Field(max_length=256)]


class Hello(_In):
    type: Literal["hello"]
    token: Token = ""
    box: Name | None = None
    views: list[Name] | None = Field(None, max_length=32)


class Watch(_In):
    type: Literal["watch"]
    box: Name
    views: list[Name] | None = Field(None, max_length=32)


class Auth(_In):
    type: Literal["auth"]
    token: Token


class Ack(_In):
    type: Literal["ack"]
    id: int = Field(ge=0, lt=2**53)
    draw_ms: float = Field(0.0, ge=0, le=60_000)


class Orbit(_In):
    type: Literal["orbit"]
    box: Name
    view: Name
    d_azimuth_deg: float = Field(0.0, ge=-180, le=180)
    d_elevation_deg: float = Field(0.0, ge=-90, le=90)


class Zoom(_In):
    type: Literal["zoom"]
    box: Name
    view: Name
    factor: float = Field(gt=0.2, lt=5.0)


class Reset(_In):
    type: Literal["reset"]
    box: Name
    view: Name


ClientMessage = Annotated[Union[Hello, Watch, Auth, Ack, Orbit, Zoom, Reset], Field(discriminator="type")]
_ADAPTER: TypeAdapter = TypeAdapter(ClientMessage)
_TYPES = "hello, watch, auth, ack, orbit, zoom, reset"


def _no_constants(name: str):
    raise ProtocolError(f"{name} is not a number JSON allows: send finite numbers")


def parse_client(text: str) -> Hello | Watch | Auth | Ack | Orbit | Zoom | Reset:
    """One browser message -> its model; ProtocolError with a message the page can show."""
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {size} bytes refused: at most {MAX_MESSAGE_BYTES}")
    try:
        data = json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"not JSON: {exc.msg} at character {exc.pos}") from None
    except RecursionError:
        raise ProtocolError("not JSON this gateway reads: nested too deeply") from None
    if not isinstance(data, dict):
        raise ProtocolError(f"a message is one JSON object with a \"type\" ({_TYPES}), not a "
                            f"{type(data).__name__}")
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as exc:
        raise ProtocolError(_first_error(exc, data)) from None


def _first_error(exc: ValidationError, data: dict) -> str:
    err = exc.errors()[0]
    kind = data.get("type")
    if err["type"] in ("union_tag_not_found", "union_tag_invalid"):
        return f"\"type\" must be one of {_TYPES} (got {json.dumps(kind)[:40]})"
    loc = ".".join(str(p) for p in err["loc"][1:]) or "(message)"
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "finite_number":
        msg = "must be a finite number"
    more = f" (+{len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{kind}: {loc}: {msg}{more}"


def valid_name(name: str) -> bool:
    return bool(_NAME_RE.match(name))


def pack_frame(header: dict, jpeg: bytes) -> bytes:
    """A binary WebSocket message: header length (u32, big-endian), JSON header, JPEG."""
    head = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack(">I", len(head)) + head + jpeg


def unpack_frame(data: bytes) -> tuple[dict, bytes]:
    """The inverse of :func:`pack_frame` (for tests and the bench)."""
    (n,) = struct.unpack_from(">I", data)
    return json.loads(data[4:4 + n]), data[4 + n:]


# -- what a trainee reads ------------------------------------------------------------------

def _round(x: float | None, nd: int = 1) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, nd)


def pose_digest(msg: PoseMessage, floor_z_mm: float) -> dict:
    """A PoseMessage as the numbers the page shows: per tool the jaw opening (degrees), the
    jaw tips' height above the floor and their gap (mm); the bean count; the frame set's BPE."""
    tools = []
    for t in msg.tools:
        kp = (list(t.keypoints_mm) + [None] * 4)[:4]
        tips = [k for k in kp[:2] if k is not None and len(k) == 3]
        height = (sum(k[2] for k in tips) / len(tips) - floor_z_mm) if tips else None
        gap = math.dist(tips[0], tips[1]) if len(tips) == 2 else None
        tools.append({"track_id": t.track_id, "jaw_opening_deg": _round(t.jaw_angle_deg),
                      "tip_height_mm": _round(height), "tip_gap_mm": _round(gap), "held": t.held})
    return {"type": "pose", "box": msg.box, "seq": msg.seq, "tools": tools, "beans": len(msg.beans),
            "bpe_px": _round(msg.bpe_px, 2)}


def stats_digest(msg: StatsMessage, missing_now: dict[str, int]) -> dict:
    """A StatsMessage as the page's health line; ``missing_now``: per camera, the frame sets it
    was missing from since the previous stats message (the message's counts are since start)."""
    return {"type": "stats", "box": msg.box, "fps": _round(msg.fps),
            "latency_ms": _round(msg.latency.median_ms), "latency_p99_ms": _round(msg.latency.p99_ms),
            "missing": {k: v for k, v in sorted(missing_now.items()) if v > 0},
            "bpe_px": _round(msg.bpe_px, 2), "degrade_level": msg.degrade_level,
            "dropped": msg.frames_dropped, "uptime_s": _round(msg.uptime_s, 0), "note": msg.note[:200]}
