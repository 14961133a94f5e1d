"""Detector, reconstruction, rendering, publishing and loop settings."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from appliance.config.base import Strict


class Detector(Strict):
    type: Literal["onnx", "oracle"] = "onnx"
    model: str = "models/easyvis-pose.onnx"
    providers: list[Literal["TensorrtExecutionProvider", "CUDAExecutionProvider",
                            "CPUExecutionProvider"]] = ["CPUExecutionProvider"]
    conf_threshold: float = Field(0.35, gt=0, lt=1)
    iou_threshold: float = Field(0.6, gt=0, lt=1)
    kpt_conf_threshold: float = Field(0.3, ge=0, lt=1)
    threads: int = Field(2, ge=1, le=64)
    # at most this many images per inference call (0: all views in one). ONNX Runtime keeps the
    # largest call's activations, so 5 at a time caps that memory at a 5-view frame set's.
    max_batch: int = Field(0, ge=0, le=64)
    # second pass on a native-resolution window around each grasper (detect.py)
    refine: bool = True
    # the grasper head model (head.py): each grasper's wrist and jaw tips again, from a 96x96
    # native-resolution crop turned along its shaft; empty: the pose model's keypoints as they are
    head_model: str = ""
    # network input [H, W] of the full pass (multiples of 32; empty: the frame letterboxed into
    # the model's export size, 256x320 for 640x480). Smaller is faster and loses small objects.
    input: list[int] = []
    # native-resolution window [H, W] of the refine pass and of tracking (multiples of 32; empty:
    # the network input, 256x320, the size of the training crops)
    window: list[int] = []
    # a full-frame detection every N frame sets; between them only windows around where the
    # tracked graspers project (guided.py). 1: every frame set is a full one.
    full_every: int = Field(1, ge=1, le=30)
    # with full_every > 1: each view's full pass in its own frame set (view v when (k + v) %
    # full_every == 0), windows in the others, so every frame set costs about the same
    staggered: bool = False
    # with full_every > 1: between full passes at most this many windows per frame set, shared by
    # the tracked tools, each taking its views in turn; a view with neither a window nor a full
    # pass is neither decoded nor run. 0: one window per tool in every view it is in. For 10
    # views, where the triangulation has views to spare: a second tool then costs views per tool,
    # not frame time (guided.py).
    max_windows: int = Field(0, ge=0, le=256)
    # with full_every > 1 and a head model: between full passes the pose model's window runs in a
    # view every pose_every-th frame set; in the others the head model alone follows the tracked
    # tools from where they project (a 96x96 crop, not a 160x224 window). 1: windows every frame
    # set; 0: windows only where the pose model has not found the tool lately (guided.py).
    pose_every: int = Field(1, ge=0, le=30)
    # staggered, with pose_every != 1: a view's whole-frame pass runs after the frame set's pose
    # is published (before the next is planned), and the head model follows the tools in that
    # view meanwhile; its beans, confirmations and new tools count from the next frame set on.
    # Takes the pose model's whole-frame pass (about 9 ms at 192x256) off the latency (guided.py).
    defer_full: bool = False
    # The guided stage's follow and window tunables (detect/guided.py); docs/results.md has the
    # measurements behind each default.
    shaft_point_mm: float = Field(30.0, gt=0, description=(
        "how far up the shaft the image's shaft axis point is placed from the wrist, mm"))
    follow_settle_px: float = Field(4.0, ge=0, description=(
        "a followed wrist found within this of its crop's centre is not read again (the head model "
        "is trained on crops about 5 px off)"))
    follow_min_peak: float = Field(0.15, ge=0, lt=1, description=(
        "a followed head whose heatmaps' mean peak is below this has gone (no detection), so a "
        "withdrawn tool leaves no phantom"))
    came_in_px: float = Field(30.0, gt=0, description=(
        "two unexplained wrists in two views' whole frames that triangulate within this are one new tool"))
    window_gate: float = Field(0.3, gt=0, le=1, description=(
        "of the window's short side: how far a tracked tool may move between frame sets"))
    window_merge: float = Field(0.15, gt=0, le=1, description=(
        "of the window's short side: two heads closer than this are one tool"))
    # OKS per-keypoint constants k_i (paper eq. 7), per class: jaw, jaw, wrist, shaft for a
    # grasper; a bean's four slots all hold its centre, and a bean is ~15 px, so its k is wider
    # (k 0.1 of a 15 px bean: OKS 0.5 at ~1.8 px)
    oks_sigmas: dict[str, list[float]] = {"grasper": [0.025, 0.025, 0.025, 0.05],
                                          "bean": [0.1, 0.1, 0.1, 0.1]}

    @field_validator("window", "input")
    @classmethod
    def _window_hw(cls, v: list[int]) -> list[int]:
        if v and (len(v) != 2 or any(x < 32 or x % 32 for x in v)):
            raise ValueError(f"needs [height, width] in pixels, multiples of 32 (e.g. [160, 224]), got {v}")
        return v

    @field_validator("oks_sigmas")
    @classmethod
    def _one_k_per_keypoint(cls, v: dict[str, list[float]]) -> dict[str, list[float]]:
        for name in ("grasper", "bean"):
            if name not in v:
                raise ValueError(f"needs an entry for class {name!r} (grasper and bean, 4 values each)")
        for name, ks in v.items():
            if name not in ("grasper", "bean"):
                raise ValueError(f"unknown class {name!r}; the classes are grasper and bean")
            if len(ks) != 4 or any(not k > 0 for k in ks):
                raise ValueError(f"{name}: needs 4 positive values (jaw_a, jaw_b, wrist, shaft), got {ks}")
        return v


class Reconstruct(Strict):
    reject_threshold_px: float = Field(10.0, gt=0)  # see config/box-5cam.toml
    min_views: int = Field(2, ge=2)
    association_threshold_px: float = Field(15.0, gt=0)
    smoothing: bool = True
    # One-Euro filter on the 3D keypoints (track.py): still tools steady, moving ones followed. With
    # the head model's keypoints its lag costs more than its smoothing saves at 3 Hz / 0.05:
    # bench/detect_modes.py --frames 300, 5 views, wrist / jaws median: 3 Hz, 0.05: 1.34 / 1.91 mm;
    # 10, 0.1: 0.86 / 1.29; 5, 0.5: 0.72 / 1.12; 10, 1.0: 0.61 / 1.15; off: 0.64 / 1.01 mm.
    one_euro_min_cutoff_hz: float = Field(10.0, gt=0)
    one_euro_beta: float = Field(1.0, ge=0)
    hold_ms: float = Field(300.0, ge=0)
    # A tool that no track claims is published (and followed) only once its wrist is in this many
    # views; a track goes on with two. bench/detect_modes.py --frames 300, shipped mode, phantoms
    # (live poses > 15 mm from every true wrist) and wrist median, 3 against 0 (no rule): 5 views
    # 1, 0.56 mm against 6, 0.59 mm; two tools 0, 0.41 against 2, 0.42; 10 views 3, 0.32 against
    # 3, 0.33; two tools 7, 0.32 against 10, 0.33. Set to 2 or 0 where a tool is rarely in three.
    birth_views: int = Field(3, ge=0)
    # The box's trocar ports [x, y, z] in mm, rig frame. A grasper pivots in its port, so the
    # shaft direction is wrist minus port: a ~170 mm baseline instead of eq. 1-2's 30 mm from the
    # wrist to the shaft point. Each tool takes the port nearest in angle to its eq. 1-2 direction,
    # if within port_max_deg (a wrong port list, a tool in an unlisted port); empty: eq. 1-2 alone.
    # 30 deg: eq. 1-2 is 10 deg off for 1 frame in 10 here; two ports of a box are >= 50 deg apart.
    ports: list[tuple[float, float, float]] = []
    port_max_deg: float = Field(30.0, gt=0, le=90)
    # The grasper's jaw length, wrist pivot to tip, in mm (the simulated tool's: 16). With it
    # the two tips are fitted as one rigid, symmetric jaw pair about the shaft axis (roll and
    # opening, appliance/jaws.py) instead of triangulated one by one; 0: triangulate each tip.
    jaw_length_mm: float = Field(0.0, ge=0, le=100)
    max_opening_deg: float = Field(90.0, gt=0, le=180)


class Viewpoint(Strict):
    name: str
    eye: tuple[float, float, float]
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = Field(60.0, gt=5, lt=170)
    width: int = Field(640, ge=16, le=4096)
    height: int = Field(480, ge=16, le=4096)

    @field_validator("name")
    @classmethod
    def _keyable(cls, v: str) -> str:
        if not v or any(c in v for c in "/*$# ?"):
            raise ValueError("a viewpoint name must be non-empty, without / * $ # ? or spaces "
                             "(it becomes a Zenoh key)")
        return v


class Render(Strict):
    background: str = "sim"     # "sim" = the simulated box, or a PLY/OBJ/GLB path
    viewpoints: list[Viewpoint] = [Viewpoint(name="side", eye=(150.0, -170.0, 110.0),
                                             target=(0.0, 15.0, 5.0))]
    backprojection: bool = False  # also render each real camera's overlay (Fig. 6)
    jpeg_quality: int = Field(80, ge=10, le=100)


class Zenoh(Strict):
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    connect: list[str] = []
    multicast_scouting: bool = False
    prefix: str = "easyvis"


class Pipeline(Strict):
    budget_ms: float = Field(33.3, gt=0)
    # when the newest frame set has waited so long that the next one is due within this many ms,
    # the main thread waits for the next one instead (the older is dropped as stale): a frame set
    # that waited most of a frame interval is what makes the latency's tail. 0: never wait.
    # bench pipeline, 5 views, one run: 0 ms 20.2 frame sets/s, latency 78.7 / 105.2 ms; 6 ms
    # 19.9/s, 72.8 / 98.5 ms; 10 ms 19.9/s, 67.9 / 94.0 ms
    catch_next_ms: float = Field(10.0, ge=0, le=100)
    # how often Python hands the GIL between the loop's threads (sys.setswitchinterval; Python's
    # default is 5 ms). A thread woken by a finished decode, inference or frame waits up to this
    # for a thread busy in numpy. bench pipeline, 5 views, full_every 8, catch_next_ms 26: 1 ms
    # 23.8 and 24.6 frame sets/s, latency 45.4 / 77.1 and 44.7 / 66.5 ms; 5 ms 23.0 and 21.9/s,
    # 48.1 / 77.5 and 50.0 / 78.1 ms; 0.5 ms 23.9/s, 46.4 / 67.9 ms
    switch_interval_ms: float = Field(1.0, gt=0, le=100)
    stats_interval_s: float = Field(1.0, gt=0)
    warmup_frames: int = Field(10, ge=0)
