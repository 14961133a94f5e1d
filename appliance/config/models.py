"""Detector, reconstruction, rendering, publishing and loop settings."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from appliance.config.base import Strict
from appliance.config.security import ZenohAcl, ZenohAuth, ZenohTls


class Detector(Strict):
    type: Literal["onnx", "oracle"] = Field("onnx", description=(
        "onnx: the pose model on ONNX Runtime (the product); oracle: the simulator's ground truth, "
        "for tests and to bound what the rest of the pipeline can do"))
    model: str = Field("models/easyvis-pose.onnx", description=(
        "the pose model (YOLOv8-Pose exported to ONNX), relative to the config's folder; "
        "the default is the shipped model"))
    providers: list[Literal["TensorrtExecutionProvider", "CUDAExecutionProvider",
                            "CPUExecutionProvider"]] = Field(["CPUExecutionProvider"], description=(
        "ONNX Runtime execution providers, the first available one used; CPU by default, "
        "which every box PC has"))
    conf_threshold: float = Field(0.35, gt=0, lt=1, description=(
        "a detection scoring below this is dropped: lower finds more small or cut-off graspers "
        "and more false ones"))
    iou_threshold: float = Field(0.6, gt=0, lt=1, description=(
        "non-maximum suppression: of two boxes of one class overlapping by more than this "
        "intersection over union, the lower-scoring one is dropped"))
    kpt_conf_threshold: float = Field(0.3, ge=0, lt=1, description=(
        "a keypoint less confident than this counts as not seen in that view (it is not "
        "triangulated from it)"))
    threads: int = Field(2, ge=1, le=64, description=(
        "ONNX Runtime intra-op threads; 2 for the 2-core box PCs the appliance was tuned on"))
    cpu_graph: bool = Field(True, description=(
        "on the CPU, run the export's graph rewritten for ONNX Runtime's kernels (no Split, the "
        "head's decode in numpy for the few candidates), checked against the export at load: the "
        "same detections for less time a call; false: the export as it is"))
    narrow_calls: int = Field(2, ge=0, le=64, description=(
        "inference calls of at most this many images (a staggered view, a window or two) run on a "
        "second, one-thread session: two threads that do not spin are slower there (a wake-up per "
        "op) and take the other core; 0: one session for all"))
    head_threads: int = Field(1, ge=0, le=64, description=(
        "ONNX Runtime threads of the head model: on one the daemon spends less CPU a frame set at "
        "the same latency (the other core runs decode, render and the deferred whole frames); "
        "0: detector.threads"))
    max_batch: int = Field(0, ge=0, le=64, description=(
        "at most this many images per inference call (0: all views in one); ONNX Runtime keeps "
        "the largest call's activations, so 5 caps that memory at a 5-view frame set's"))
    refine: bool = Field(True, description=(
        "a second pass of the pose model on a native-resolution window around each grasper found"))
    head_model: str = Field("", description=(
        "the grasper head model (ONNX): each grasper's wrist and jaw tips again from a 96x96 "
        "native-resolution crop turned along its shaft; empty: the pose model's keypoints as they are"))
    input: list[int] = Field([], description=(
        "network input [H, W] in px of the whole-frame pass (multiples of 32); smaller is faster "
        "and loses small objects; empty: the model's export size (256x320 for 640x480)"))
    window: list[int] = Field([], description=(
        "native-resolution window [H, W] in px of the refine pass and of tracking (multiples of "
        "32); empty: the network input, the size of the training crops"))
    full_every: int = Field(1, ge=1, le=30, description=(
        "a whole-frame detection every N frame sets, in between only windows where the tracked "
        "graspers project (detect/guided.py); 1: every frame set is a whole one"))
    staggered: bool = Field(False, description=(
        "with full_every > 1: each view's whole frame in its own frame set (view v when "
        "(k + v) % full_every == 0), so every frame set costs about the same"))
    max_windows: int = Field(0, ge=0, le=256, description=(
        "with full_every > 1: at most this many windows a frame set between whole frames, shared "
        "by the tracked tools (unread views are not decoded); 0: one per tool in every view it is in"))
    pose_every: int = Field(1, ge=0, le=30, description=(
        "with full_every > 1 and a head model: the pose model's window every Nth frame set, the "
        "head model alone following the tool in between; 1: every frame set; 0: only where the "
        "pose model has not found the tool lately"))
    defer_full: bool = Field(False, description=(
        "staggered, with pose_every != 1: a view's whole-frame pass runs after the frame set's "
        "pose is published (the head model follows the tool there meanwhile), taking it off the "
        "latency"))
    defer_async: bool = Field(True, description=(
        "with defer_full: the deferred whole frames start on a worker thread (the other core) "
        "when deferred, beside the reconstruction, and count as without it"))
    shaft_point_mm: float = Field(30.0, gt=0, description=(
        "how far up the shaft the image's shaft axis point is placed from the wrist, mm"))
    follow_settle_px: float = Field(6.0, ge=0, description=(
        "a followed wrist found within this of its crop's centre is not read again (the head model "
        "is trained on crops about 5 px off)"))
    follow_lead: float = Field(0.5, ge=0, le=2, description=(
        "a followed crop is placed this much of the tool's last move in each view ahead of where "
        "it was (0: where it was): fewer crops read twice (follow_settle_px); a whole move ahead "
        "overshoots the head model's wrist"))
    follow_min_peak: float = Field(0.15, ge=0, lt=1, description=(
        "a followed head whose heatmaps' mean peak is below this has gone (no detection), so a "
        "withdrawn tool leaves no phantom"))
    came_in_px: float = Field(30.0, gt=0, description=(
        "two unexplained wrists in two views' whole frames that triangulate within this are one new tool"))
    window_gate: float = Field(0.3, gt=0, le=1, description=(
        "of the window's short side: how far a tracked tool may move between frame sets"))
    window_merge: float = Field(0.15, gt=0, le=1, description=(
        "of the window's short side: two heads closer than this are one tool"))
    oks_sigmas: dict[str, list[float]] = Field({"grasper": [0.025, 0.025, 0.025, 0.05],
                                                "bean": [0.1, 0.1, 0.1, 0.1]}, description=(
        "OKS per-keypoint constants k_i (paper eq. 7) per class (jaw A, jaw B, wrist, shaft); "
        "a bean's four slots all hold its centre and it is ~15 px across, so its k is wider "
        "(0.1: OKS 0.5 at ~1.8 px)"))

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
    reject_threshold_px: float = Field(10.0, gt=0, description=(
        "a view is dropped from a keypoint's triangulation beyond this reprojection error, px; "
        "10 keeps BPE under 3 px without dropping good views"))
    min_views: int = Field(2, ge=2, description=(
        "views a keypoint needs to be triangulated; 2, the fewest a point can be triangulated from"))
    association_threshold_px: float = Field(15.0, gt=0, description=(
        "a detection joins a tool hypothesis across views when it reprojects within this, px"))
    smoothing: bool = Field(True, description=(
        "One-Euro filter on the 3D keypoints (reconstruct/track.py): still tools steady, moving "
        "ones followed"))
    one_euro_min_cutoff_hz: float = Field(10.0, gt=0, description=(
        "the One-Euro filter's cutoff at rest, Hz; lower is steadier and lags more, and with the "
        "head model's keypoints lag costs more than smoothing saves"))
    one_euro_beta: float = Field(1.0, ge=0, description=(
        "the One-Euro filter's speed coefficient: how fast the cutoff rises with speed, so a "
        "moving tool is followed with little lag"))
    hold_ms: float = Field(300.0, ge=0, description=(
        "a track that loses its detections is published at its last pose (marked held) this long, "
        "ms, then dropped; 300 bridges about 9 missed frame sets at 30 fps"))
    birth_views: int = Field(3, ge=0, description=(
        "a tool no track claims is published only with its wrist in this many views (two rays "
        "always nearly meet, so two cannot be checked); a track goes on with two; 0: no rule"))
    bean_birth_views: int = Field(3, ge=0, description=(
        "a bean no track claims is published only when this many views see it, for the same "
        "reason: a false match of two views lands anywhere along their rays (metres away on a "
        "real recording); a track goes on with two; 0: no rule"))
    confirm_sets: int = Field(3, ge=1, le=30, description=(
        "a new tool or bean is published once it has been reconstructed in this many frame sets "
        "in a row, each from birth_views (bean_birth_views) views: false detections of three views "
        "meet by chance now and then, not frame after frame (a ChArUco board's recording: twice in "
        "a row at most); 3 costs a new tool 67 ms at 30 fps; 1: at once"))
    working_volume_mm: list[tuple[float, float, float]] = Field([], description=(
        "two opposite corners [[x, y, z], [x, y, z]] of the box's working volume, mm, rig frame: "
        "a tool or bean with a point outside it is not published; empty: the box around the "
        "cameras, the ports and the rig frame's origin, widened by working_margin_mm"))
    working_margin_mm: float = Field(150.0, gt=0, le=5000, description=(
        "with working_volume_mm empty: how far the working volume reaches past the cameras, the "
        "ports and the origin, mm; 150 holds the simulated box (300 x 240 x 160 mm) around one "
        "array and its ports, and a trainer's floor a board's width past its origin"))
    ports: list[tuple[float, float, float]] = Field([], description=(
        "the box's trocar ports [x, y, z], mm, rig frame: the shaft runs from the tool's port to "
        "its wrist, a ~170 mm baseline against eq. 1-2's 30 mm; empty: eq. 1-2 alone"))
    port_max_deg: float = Field(30.0, gt=0, le=90, description=(
        "a tool takes the port nearest in angle to its eq. 1-2 direction only within this, deg "
        "(a wrong list, an unlisted port); two ports of a box are >= 50 deg apart"))
    jaw_length_mm: float = Field(0.0, ge=0, le=100, description=(
        "the grasper's jaw length, wrist pivot to tip, mm: the two tips are fitted as one rigid, "
        "symmetric jaw pair about the shaft (reconstruct/jaws.py); 0: each tip triangulated alone"))
    max_opening_deg: float = Field(90.0, gt=0, le=180, description=(
        "the widest jaw opening the jaw fit searches, deg; 90 is well beyond the simulated grasper's 48"))

    @field_validator("working_volume_mm")
    @classmethod
    def _two_corners(cls, v: list) -> list:
        if v and (len(v) != 2 or any(a == b for a, b in zip(*v))):
            raise ValueError(f"needs two opposite corners [[x, y, z], [x, y, z]] that differ in x, y "
                             f"and z (mm), or [] for the box around the cameras and ports; got {v}")
        return v


class Viewpoint(Strict):
    name: str = Field(..., description=(
        "the view's name, the last part of its Zenoh key (`<prefix>/<box>/view/<name>`)"))
    eye: tuple[float, float, float] = Field(..., description=(
        "where the virtual camera is, [x, y, z] mm in the rig frame"))
    target: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description=(
        "the point it looks at, mm; the rig frame's origin (the board's, on the box floor) by default"))
    up: tuple[float, float, float] = Field((0.0, 0.0, 1.0), description=(
        "the direction that is up in the image; the rig frame's z is up"))
    fov_deg: float = Field(60.0, gt=5, lt=170, description="horizontal field of view, deg")
    width: int = Field(640, ge=16, le=4096, description=(
        "rendered image width, px; 640x480 by default, the cameras' size"))
    height: int = Field(480, ge=16, le=4096, description="rendered image height, px")

    @field_validator("name")
    @classmethod
    def _keyable(cls, v: str) -> str:
        if not v or any(c in v for c in "/*$# ?"):
            raise ValueError("a viewpoint name must be non-empty, without / * $ # ? or spaces "
                             "(it becomes a Zenoh key)")
        return v


class Render(Strict):
    background: str = Field("sim", description=(
        "the box drawn behind the tools: \"sim\", the simulated box, or a PLY/OBJ/GLB mesh in mm"))
    viewpoints: list[Viewpoint] = Field([Viewpoint(name="side", eye=(150.0, -170.0, 110.0),
                                                   target=(0.0, 15.0, 5.0))], description=(
        "the virtual viewpoints rendered and published; one side view by default, the view "
        "the laparoscope cannot give"))
    backprojection: bool = Field(False, description=(
        "also render each real camera's view with the 3D model over it (the paper's Fig. 6)"))
    jpeg_quality: int = Field(80, ge=10, le=100, description=(
        "JPEG quality of the published views: higher is sharper and more bytes on the network"))
    only_watched: bool = Field(True, description=(
        "render and encode a viewpoint (or overlay) only while some display subscribes to it: "
        "an unwatched view costs its render and JPEG time on the box's cores for nothing"))
    max_viewpoints: int = Field(4, ge=1, le=32, description=(
        "at most this many viewpoints, the configured ones included: a control message naming a "
        "new one beyond it is refused (each costs a render, about 14 ms on 2 cores, and GPU memory)"))
    viewpoint_margin_mm: float = Field(1500.0, gt=0, le=10000, description=(
        "a control message's eye and target must lie within this of the box around the cameras, "
        "the ports and the configured viewpoints, mm; 1500, the farthest the display's orbit goes"))

    @model_validator(mode="after")
    def _within_max(self) -> "Render":
        if len(self.viewpoints) > self.max_viewpoints:
            raise ValueError(f"{len(self.viewpoints)} viewpoints, more than max_viewpoints "
                             f"({self.max_viewpoints}): raise max_viewpoints or list fewer")
        names = [vp.name for vp in self.viewpoints]
        if len(set(names)) != len(names):
            raise ValueError(f"viewpoint names must differ (they are Zenoh keys): {names}")
        return self


class Zenoh(Strict):
    mode: Literal["peer", "client"] = Field("peer", description=(
        "peer: displays connect to the appliance directly; client: it cannot listen and reaches "
        "them through the router or peer in connect"))
    listen: list[str] = Field(["tcp/127.0.0.1:7447"], description=(
        "endpoints the session listens on; loopback by default, so nothing is exposed until set"))
    connect: list[str] = Field([], description=(
        "endpoints (a router or peers) to connect to, e.g. the operating-room network's router"))
    multicast_scouting: bool = Field(False, description=(
        "multicast and gossip scouting; off, so the session reaches only the endpoints named"))
    prefix: str = Field("easyvis", description=(
        "the first part of every key (`<prefix>/<box>/...`), to share a Zenoh network with others"))
    tls: ZenohTls = Field(ZenohTls(), description=(
        "TLS for tls/ endpoints: the site CA, this node's certificate and key, mutual TLS"))
    auth: ZenohAuth = Field(ZenohAuth(), description="Zenoh's user/password authentication")
    acl: ZenohAcl = Field(ZenohAcl(), description="who may view and who may move viewpoints")
    insecure: bool = Field(False, description=(
        "say that listening beyond loopback without TLS is meant (a closed lab network): the "
        "warning at start and in doctor becomes a note; anyone who reaches the port may then move "
        "viewpoints and publish poses the displays would show"))
    control_rate_hz: float = Field(10.0, gt=0, le=1000, description=(
        "control messages a second one source may send (the Zenoh id it stamps); more are refused "
        "and counted; all sources together get 4 times this"))
    control_burst: int = Field(20, ge=1, le=1000, description=(
        "control messages one source may send at once before control_rate_hz applies"))


class Pipeline(Strict):
    budget_ms: float = Field(33.3, gt=0, description=(
        "a frame set's time budget, ms: one over it is a deadline miss, and renders over it "
        "degrade the novel views; 33.3, one frame at 30 fps"))
    catch_next_ms: float = Field(10.0, ge=0, le=100, description=(
        "when the next frame set is due within this, ms, the loop waits for it instead of taking "
        "the stale one (which makes the latency's tail); 0: never wait"))
    switch_interval_ms: float = Field(1.0, gt=0, le=100, description=(
        "how often Python hands the GIL between the loop's threads, ms (sys.setswitchinterval; "
        "Python's 5 ms keeps a woken stage waiting on one busy in numpy)"))
    stats_interval_s: float = Field(1.0, gt=0, description=(
        "how often the stats line is printed and published, s"))
    warmup_frames: int = Field(10, ge=0, description=(
        "frame sets left out of the timing and latency figures at start, while the sessions warm up"))
