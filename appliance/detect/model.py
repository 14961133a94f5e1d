"""The pose detector: one ONNX Runtime call finds graspers and beans in all V views.

Input: V BGR uint8 frames (OpenCV order, any size; 640x480 in the box trainer),
``None`` for a view that has no frame. Output: per view a list of ``Detection``
in that view's image pixels. The model is an Ultralytics YOLOv8-Pose export,
output ``[B, 4 + nc + 3K, A]``: cx, cy, w, h in input pixels, nc class scores
already sigmoid-ed (no objectness), then per keypoint x, y in input pixels and
an already sigmoid-ed confidence. On the CPU the export's graph is rewritten at load
(graph.py, ``cpu_graph``): it then ends before the head's decode, and ``RawHead.decode`` gives
the same columns for the candidates.

Every present view is letterboxed (Ultralytics' LetterBox: linear resize,
centred, grey 114 padding, BGR -> RGB, /255) into one preallocated
``(V, 3, H, W)`` float32 batch at a rectangular input (256x320 for 4:3 frames,
not a padded square). The two jaw tips are symmetric: the detector keeps the
model's slot order and does not try to order them; the reconstruction does.

Refine pass (``refine``): a letterboxed 640x480 frame shows a grasper at half
size, and its keypoints come out a few pixels off. With ``refine`` on, every
grasper found is looked at again in a second call: a window of the input size
cut from the frame at native resolution around its box (no scaling; the model
is trained on such windows too, ``appliance dataset crops``), all windows of the
frame set in one batch. The window's keypoints replace the first pass's where
they fall inside it; beans keep the first pass (they are already ~1 px).

Bad frames never raise: a frame that is not ``(H, W, 3)`` uint8 (any size), or
a blank one (uniform: all black, all white), yields an empty list for that view, a warning in the log (once per view and
reason) and a count in ``Detector.rejected``; the other views are detected as
usual. A ModelError naming the file and what is wrong comes from the
constructor (missing, corrupt or incompatible model: ``onnx_model.py`` opens and
checks it) or from a failed inference
(e.g. a GPU out of memory), never a bare onnxruntime exception.
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from appliance.errors import ModelError
from appliance.memory import release_freed
from appliance.detect.boxes import Letterbox, nms, rect_input
from appliance.detect.graph import cpu_session
from appliance.detect.head import HeadModel
from appliance.detect.onnx_model import make_session, read_model_info
from appliance.detect.runtime import onnxruntime
from appliance.detect.windows import merge_refined
from appliance.skeleton import CLASSES, GRASPER, KEYPOINTS

log = logging.getLogger(__name__)

PAD_VALUE = 114


@dataclass(frozen=True, eq=False)
class Detection:
    """One object in one view, in that view's image pixels.

    box: (4,) x0 y0 x1 y1; keypoints: (K, 2) x y; kpt_conf: (K,) in [0, 1].
    Arrays are read-only. head_peak: how sure the head model was of the wrist and jaw tips
    it placed (head.add_peaks), NaN where it did not place them.
    """

    cls: int
    score: float
    box: np.ndarray
    keypoints: np.ndarray
    kpt_conf: np.ndarray
    head_peak: float = float("nan")


class Detector:
    """YOLOv8-Pose on ONNX Runtime for V views per call.

    ``detect(images)`` takes V frames ((H, W, 3) BGR uint8, or None) and returns
    V lists of Detection. ``.provider`` names the execution provider that runs,
    ``.input_hw`` the network input, ``.rejected`` counts refused frames by reason.
    """

    def __init__(self, model: str | Path = "models/easyvis-pose.onnx",
                 providers: Sequence[str] = ("CPUExecutionProvider",),
                 conf_threshold: float = 0.35, iou_threshold: float = 0.6, threads: int = 2,
                 *, frame_hw: tuple[int, int] = (480, 640), input_hw: tuple[int, int] | None = None,
                 max_det: int = 100, max_views: int = 8, kpt_shape: tuple[int, int] = (4, 3),
                 names: Sequence[str] | None = CLASSES, spin: bool = False, blank_range: int = 8,
                 refine: bool = False, refine_min_score: float | None = None,
                 refine_max_per_view: int = 4, window_hw: tuple[int, int] | None = None,
                 max_batch: int = 0, head_model: str | Path | None = None,
                 head_kpt_conf: float = 0.3, narrow_calls: int = 0, head_threads: int = 0,
                 cpu_graph: bool = True) -> None:
        self.path = Path(model)
        # the grasper head model (head.py): wrist and jaw tips again from a turned native crop
        self.head = HeadModel(head_model, list(providers), int(head_threads or threads)) if head_model else None
        self.head_kpt_conf = float(head_kpt_conf)
        self.head_refined = 0
        self.max_batch = int(max_batch)  # 0: all views in one call
        self.conf_threshold = float(conf_threshold)
        self.iou_threshold = float(iou_threshold)
        self.max_det = int(max_det)
        self.blank_range = int(blank_range)
        self.refine = bool(refine)
        # which graspers get a window: the confident ones, at most a few per view (a box has two
        # tools; an mAP sweep at conf 0.001 must not cut a window for every weak candidate)
        self.refine_min_score = self.conf_threshold if refine_min_score is None else float(refine_min_score)
        self.refine_max_per_view = int(refine_max_per_view)
        providers = list(providers)
        ort = onnxruntime()             # telemetry off, its logger quiet (detect/runtime.py)

        # TensorRT builds its engine for a range of input shapes, known only after the metadata is
        # read: read it with a CPU session first.
        trt = "TensorrtExecutionProvider" in providers and \
            "TensorrtExecutionProvider" in ort.get_available_providers()
        self.session = make_session(self.path, ["CPUExecutionProvider"] if trt else providers,
                                     int(threads), spin)
        self.info = info = read_model_info(self.session, self.path)
        if info.kpt_shape != tuple(kpt_shape):
            raise ModelError(f"{self.path}: model has kpt_shape {list(info.kpt_shape)}, the appliance needs "
                             f"{list(kpt_shape)} ({', '.join(KEYPOINTS)} with x, y, confidence)")
        if names is not None and tuple(info.names[i] for i in sorted(info.names)) != tuple(names):
            raise ModelError(f"{self.path}: model classes {info.names} differ from the appliance's "
                             f"{dict(enumerate(names))}")
        if input_hw is None:
            input_hw = rect_input(frame_hw, info.imgsz, info.stride) if info.dynamic else info.imgsz
        elif not info.dynamic and tuple(input_hw) != info.imgsz:
            raise ModelError(f"{self.path}: model has a fixed input {info.imgsz}, not {tuple(input_hw)}")
        self.input_hw = tuple(int(x) for x in input_hw)
        # refine / tracking windows: the network input by default (the training crops' size)
        self.window_hw = self.input_hw if window_hw is None else tuple(int(x) for x in window_hw)
        if not info.dynamic and self.window_hw != self.input_hw:
            raise ModelError(f"{self.path}: model has a fixed input {info.imgsz}; windows of "
                             f"{self.window_hw} need a dynamic-shape export")
        if trt:
            self.session = make_session(self.path, providers, int(threads), spin,
                                         trt_shape=(info.input_name, max_views, self.input_hw))
        self.provider = self.session.get_providers()[0]
        # On the CPU, the export rewritten for ONNX Runtime's kernels and checked against it (graph.py);
        # raw_head: its layout, where it runs. graph: which graph runs, and why, for doctor.
        self.raw_head, rewritten, self.graph = None, None, "the export's"
        if cpu_graph and self.provider == "CPUExecutionProvider":
            lean, why = cpu_session(self.session, self.path, info.nc, info.kpt_shape[0], self.input_hw,
                                    int(threads), spin, info.batch)
            if lean:
                self.session, rewritten, self.raw_head = lean
                self.graph = "rewritten for the CPU (split convolutions, raw head), checked"
            else:
                self.graph = f"the export's ({why})"
                log.info("%s: the export's graph runs as it is: %s", self.path, why)
        # calls of at most narrow_calls images (a staggered view, a window or two) on a one-thread
        # CPU session: there a second pool thread that does not spin only adds a wake-up per op
        # (a fixed-batch export runs every call in chunks on the one session: no second one)
        self.narrow_calls = (int(narrow_calls) if self.provider == "CPUExecutionProvider" and threads > 1
                             and info.batch is None else 0)
        self._narrow = (make_session(self.path, ["CPUExecutionProvider"], 1, False, graph=rewritten)
                        if self.narrow_calls else None)
        if self.raw_head:
            release_freed()             # what the export's session and the check held
        self.names = info.names
        self.nk = info.kpt_shape[0]
        self.rejected: Counter[str] = Counter()
        self._warned: set[tuple[int, str]] = set()
        self._output = self.session.get_outputs()[0].name
        self._batch = np.empty((0, 3, *self.input_hw), np.float32)
        self._windows = np.empty((0, 3, *self.input_hw), np.float32)
        self._slot_hw: list[tuple[int, int] | None] = []
        self._boxes: dict[tuple[int, int], Letterbox] = {}
        self._resized: dict[tuple[int, int], np.ndarray] = {}
        self._bound: dict[tuple[str, int], tuple] = {}  # (batch, n) -> (io binding, output, OrtValues)

    @classmethod
    def from_config(cls, cfg, resolve: Callable[[str], Path] = Path, **kwargs) -> Detector:
        """From an ``appliance.config.Detector`` section; ``resolve`` maps the model path (cfg.resolve)."""
        return cls(resolve(cfg.model), providers=list(cfg.providers), conf_threshold=cfg.conf_threshold,
                   iou_threshold=cfg.iou_threshold, threads=cfg.threads, refine=cfg.refine,
                   window_hw=tuple(cfg.window) if cfg.window else None, max_batch=cfg.max_batch,
                   head_model=resolve(cfg.head_model) if cfg.head_model else None,
                   head_kpt_conf=cfg.kpt_conf_threshold, narrow_calls=cfg.narrow_calls,
                   head_threads=cfg.head_threads, cpu_graph=cfg.cpu_graph,
                   **({"input_hw": tuple(cfg.input)} if cfg.input else {}), **kwargs)

    def __repr__(self) -> str:
        return (f"Detector({self.path.name}, {self.provider}, input {self.input_hw[0]}x{self.input_hw[1]}, "
                f"{self.info.nc} classes, {self.nk} keypoints{', refine' if self.refine else ''})")

    # -- input -------------------------------------------------------------------------------
    def _check(self, view: int, image) -> str | None:
        """Why a frame cannot be used, or None."""
        if not isinstance(image, np.ndarray):
            return f"not an array ({type(image).__name__})"
        if image.dtype != np.uint8:
            return f"dtype {image.dtype}, expected uint8"
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
            return f"shape {image.shape}, expected (H, W, 3) BGR"
        # A uniform frame (lens cap, lights off, a stalled capture) has nothing to find, but a model
        # can still fire on it: skip it. Every 4th row is enough: one OpenCV pass over a 2D view
        # of them, 5 us at 640x480 (numpy's min and max over every 4th pixel of 3D: 230 us, and
        # the guided stage checks a frame more than once a frame set).
        if image.flags.c_contiguous:
            lo, hi = cv2.minMaxLoc(image.reshape(image.shape[0], -1)[::4])[:2]
        else:
            sub = image[::4, ::4]
            lo, hi = sub.min(), sub.max()
        if int(hi) - int(lo) <= self.blank_range:
            return f"blank frame (uniform, max - min <= {self.blank_range})"
        return None

    def _reject(self, view: int, reason: str) -> None:
        self.rejected[reason] += 1
        if (view, reason) not in self._warned:
            self._warned.add((view, reason))
            log.warning("view %d: frame refused: %s (no detections for it)", view, reason)

    def _ensure_batch(self, n: int) -> np.ndarray:
        """The (n, 3, H, W) batch, made once for the most views seen (not per frame set)."""
        if self._batch.shape[0] < n:
            self._batch = np.full((n, 3, *self.input_hw), PAD_VALUE / 255.0, np.float32)
            self._slot_hw = [None] * n
            self._bound = {k: b for k, b in self._bound.items() if k[0].split("@")[0] != "frames"}
        return self._batch

    def _fill(self, slot: int, image: np.ndarray) -> Letterbox:
        hw = image.shape[:2]
        lb = self._boxes.get(hw)
        if lb is None:
            lb = self._boxes[hw] = Letterbox.fit(hw, self.input_hw)
            self._resized[hw] = np.empty((lb.nh, lb.nw, 3), np.uint8)
        dst = self._batch[slot]
        if self._slot_hw[slot] != hw:  # a different placement: repaint the padding once
            dst.fill(PAD_VALUE / 255.0)
            self._slot_hw[slot] = hw
        if (lb.nh, lb.nw) == hw:
            resized = image
        else:
            resized = cv2.resize(image, (lb.nw, lb.nh), dst=self._resized[hw], interpolation=cv2.INTER_LINEAR)
        # BGR HWC uint8 -> RGB CHW float in [0, 1], written straight into the batch.
        np.multiply(resized[:, :, ::-1].transpose(2, 0, 1), np.float32(1 / 255.0),
                    out=dst[:, lb.top:lb.top + lb.nh, lb.left:lb.left + lb.nw], casting="unsafe")
        return lb

    # -- inference ---------------------------------------------------------------------------
    def detect(self, images: Sequence[np.ndarray | None], heads: bool = True) -> list[list[Detection]]:
        """Detections for V views in one inference call. images: V frames or None -> V lists.
        ``heads``: the head model's wrist and jaw tips (if there is one); a caller that has more
        passes to add (guided.py) says False and calls ``refine_heads`` once on the lot."""
        out: list[list[Detection]] = [[] for _ in images]
        present: list[int] = []
        for v, im in enumerate(images):
            if im is None:
                continue
            why = self._check(v, im)
            if why:
                self._reject(v, why)
            else:
                present.append(v)
        if not present:
            return out
        self._ensure_batch(len(present))
        boxes = [self._fill(slot, images[v]) for slot, v in enumerate(present)]
        try:
            raw = self._infer(len(present))
        except Exception as exc:  # onnxruntime's own error types (e.g. a GPU out of memory)
            raise ModelError(f"{self.path}: inference on {self.provider} failed: {exc}") from exc
        for slot, v in enumerate(present):
            out[v] = self._decode(raw[slot], boxes[slot])
        if self.refine:
            self._refine(images, out)
        if heads:
            self.refine_heads(images, out)
        return out

    def refine_heads(self, images: Sequence[np.ndarray | None], detections: list[list[Detection]]) -> None:
        """The head model's wrist and jaw tips for every grasper of ``detections`` (per view,
        image px), in one call; nothing without a head model."""
        if self.head is not None:
            self.head_refined += self.head.refine(images, detections, self.head_kpt_conf)

    def _refine(self, images: Sequence[np.ndarray | None], out: list[list[Detection]]) -> None:
        """Second pass: each confident grasper again in a native-resolution window around its box."""
        jobs = []  # (view, index in out[view], window centre x, y)
        for v, dets in enumerate(out):
            tools = [j for j, d in enumerate(dets) if d.cls == GRASPER and d.score >= self.refine_min_score]
            for j in sorted(tools, key=lambda j: -dets[j].score)[:self.refine_max_per_view]:
                b = dets[j].box
                jobs.append((v, j, (b[0] + b[2]) / 2, (b[1] + b[3]) / 2))
        found = self.detect_windows(images, [(v, cx, cy) for v, _, cx, cy in jobs])
        for (v, j, _, _), (x0, y0, dets) in zip(jobs, found):
            cands = [d for d in dets if d.cls == GRASPER]
            if cands:
                out[v][j] = merge_refined(out[v][j], cands, x0, y0, *self.window_hw[::-1], images[v].shape[:2])
        # two first-pass boxes of one grasper (one over its head, one over more of the tool) come
        # out of their windows as one: NMS once more
        for v in {v for v, *_ in jobs}:
            tools = [d for d in out[v] if d.cls == GRASPER]
            if len(tools) > 1:
                keep = nms(np.array([d.box for d in tools]), np.array([d.score for d in tools]),
                           self.iou_threshold, self.max_det)
                kept = {id(tools[i]) for i in keep}
                out[v] = [d for d in out[v] if d.cls != 0 or id(d) in kept]

    def detect_windows(self, images: Sequence[np.ndarray | None],
                       centres: Sequence[tuple[int, float, float]]) -> list[tuple[int, int, list[Detection]]]:
        """Detections in native-resolution windows of ``window_hw``, all in one inference call.
        Without the head model: the caller maps them to frame px and calls ``refine_heads``.

        centres: (view, x, y) per window, placed there and shifted to lie inside the frame.
        Returns per window (x0, y0, detections in window pixels); a view with no usable
        frame, or one smaller than the window, gives (0, 0, [])."""
        wh, ww = self.window_hw
        slots, result = [], [(0, 0, [])] * len(centres)
        for i, (v, cx, cy) in enumerate(centres):
            im = images[v] if 0 <= v < len(images) else None
            if im is None or self._check(v, im) is not None or im.shape[0] < wh or im.shape[1] < ww:
                continue
            fh, fw = im.shape[:2]
            x0 = int(np.clip(round(cx - ww / 2), 0, fw - ww))
            y0 = int(np.clip(round(cy - wh / 2), 0, fh - wh))
            slots.append((i, v, x0, y0))
        if not slots:
            return result
        if self._windows.shape[0] < len(slots) or self._windows.shape[2:] != (wh, ww):
            self._windows = np.empty((max(len(slots), self._windows.shape[0]), 3, wh, ww), np.float32)
            self._bound = {k: b for k, b in self._bound.items() if k[0].split("@")[0] != "windows"}
        for slot, (_, v, x0, y0) in enumerate(slots):
            win = images[v][y0:y0 + wh, x0:x0 + ww]
            np.multiply(win[:, :, ::-1].transpose(2, 0, 1), np.float32(1 / 255.0),
                        out=self._windows[slot], casting="unsafe")
        try:
            raw = self._infer(len(slots), self._windows, "windows")
        except Exception as exc:
            raise ModelError(f"{self.path}: inference on {self.provider} failed: {exc}") from exc
        ident = Letterbox((wh, ww), wh, ww, 0, 0)
        for slot, (i, _, x0, y0) in enumerate(slots):
            result[i] = (x0, y0, self._decode(raw[slot], ident, self.window_hw))
        return result

    def _infer(self, n: int, source: np.ndarray | None = None, key: str = "frames") -> np.ndarray:
        """Raw output (n, C, A) for the first n slots of the batch (or of ``source``): C = 4 + nc + 3K
        from the export, 4R + nc + 3K from the rewritten graph (``raw_head``)."""
        import onnxruntime as ort

        batch = (self._batch if source is None else source)[:n]
        if self.max_batch and n > self.max_batch:
            # ONNX Runtime's arena keeps the largest call's activations for good: 10 views in
            # two calls of 5 hold half of it, at the same speed on CPU.
            m = self.max_batch
            return np.concatenate([self._infer(min(m, n - i), batch[i:], f"{key}@{i}")
                                   for i in range(0, n, m)])
        b = self.info.batch
        if b is not None and b != n:
            # A fixed-batch export: run it in chunks of its batch size.
            parts = []
            for i in range(0, n, b):
                chunk = batch[i:i + b]
                if chunk.shape[0] < b:
                    chunk = np.concatenate([chunk, np.repeat(chunk[-1:], b - chunk.shape[0], 0)])
                parts.append(self.session.run([self._output], {self.info.input_name: chunk})[0])
            return np.concatenate(parts)[:n]
        bound = self._bound.get((key, n))
        if bound is None:
            # First time with n views: learn the output shape, then bind input and output buffers
            # so later calls neither allocate nor copy (on the session that n images take).
            session = self._narrow if n <= self.narrow_calls else self.session
            out = session.run([self._output], {self.info.input_name: batch})[0]
            binding = session.io_binding()
            buf = np.empty_like(out)
            # The OrtValues wrap the numpy memory (no copy); keep them alive with the binding.
            values = (ort.OrtValue.ortvalue_from_numpy(batch), ort.OrtValue.ortvalue_from_numpy(buf))
            binding.bind_ortvalue_input(self.info.input_name, values[0])
            binding.bind_ortvalue_output(self._output, values[1])
            self._bound[(key, n)] = (session, binding, buf, values)
            return out
        session, binding, buf, _ = bound
        session.run_with_iobinding(binding)
        return buf

    def decode(self, pred: np.ndarray, frame_hw: tuple[int, int]) -> list[Detection]:
        """Detections from one view's raw output for a frame of ``frame_hw``: ``(4 + nc + 3K, A)`` from
        the export, ``(4R + nc + 3K, A)`` where the graph was rewritten (``raw_head``)."""
        return self._decode(pred, Letterbox.fit(tuple(frame_hw), self.input_hw))

    def _decode(self, pred: np.ndarray, lb: Letterbox, input_hw: tuple[int, int] | None = None) -> list[Detection]:
        """One image's raw output -> detections in frame px; ``input_hw``: the call's input (windows')."""
        nc, nk = self.info.nc, self.nk
        first = 4 * self.raw_head.reg_max if self.raw_head else 4
        scores = pred[first:first + nc]                           # (nc, A)
        idx = np.flatnonzero(scores.max(0) > self.conf_threshold)
        if idx.size == 0:
            return []
        picked = scores[:, idx]                                   # class and score of the candidates only
        cls = picked.argmax(0)
        conf = picked[cls, np.arange(idx.size)]
        if self.raw_head:                                         # the export's columns, for these anchors
            cand = self.raw_head.decode(pred, idx, input_hw or self.input_hw)
        else:
            cand = pred[:, idx].T.astype(np.float64)              # (N, C)
        if idx.size > 30000:                                      # Ultralytics' max_nms
            top = np.argsort(-conf, kind="stable")[:30000]
            cand, cls, conf = cand[top], cls[top], conf[top]
        cx, cy, w, h = cand[:, 0], cand[:, 1], cand[:, 2], cand[:, 3]
        xyxy = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)
        # Per-class NMS in one pass: offset each class far apart (the Ultralytics trick).
        offset = (cls * 7680.0)[:, None]
        keep = nms(xyxy + offset, conf, self.iou_threshold, self.max_det)
        gx, gy = lb.gain_xy
        fh, fw = lb.frame_hw
        box = (xyxy[keep] - (lb.left, lb.top, lb.left, lb.top)) / (gx, gy, gx, gy)
        np.clip(box, 0, (fw, fh, fw, fh), out=box)
        kp = cand[keep, 4 + nc:].reshape(-1, nk, 3)
        kxy = (kp[..., :2] - (lb.left, lb.top)) / (gx, gy)
        np.clip(kxy, 0, (fw, fh), out=kxy)
        dets = []
        for j, i in enumerate(keep):
            b, k, c = box[j], kxy[j], kp[j, :, 2].copy()
            for a in (b, k, c):
                a.setflags(write=False)
            dets.append(Detection(int(cls[i]), float(conf[i]), b, k, c))
        return dets
