"""Opening the pose model: an ONNX Runtime session on the configured providers, and the
Ultralytics metadata (task, names, kpt_shape, imgsz, stride, batch) read and checked.

Every failure is a ModelError naming the file and what to do; never a bare
onnxruntime exception.
"""
from __future__ import annotations

import ast
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from appliance.detect.runtime import log_severity, onnxruntime
from appliance.errors import ModelError

log = logging.getLogger("appliance.detect.model")

PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")


@dataclass(frozen=True)
class ModelInfo:
    """What the model's metadata and graph say about it."""

    path: Path
    names: dict[int, str]
    kpt_shape: tuple[int, int]
    imgsz: tuple[int, int]          # (H, W) the model was exported at
    stride: int
    batch: int | None               # None: dynamic batch
    dynamic: bool                   # input H, W may vary
    input_name: str

    @property
    def nc(self) -> int:
        return len(self.names)


def _literal(meta: dict[str, str], key: str, path: Path):
    try:
        return ast.literal_eval(meta[key])
    except KeyError:
        return None
    except (ValueError, SyntaxError):
        raise ModelError(f"{path}: metadata {key!r} = {meta[key]!r} is not readable") from None


def read_model_info(session, path: Path) -> ModelInfo:
    """Read and check the Ultralytics metadata of an ONNX Runtime session."""
    meta = session.get_modelmeta().custom_metadata_map
    task = meta.get("task")
    kpt_shape = _literal(meta, "kpt_shape", path)
    if task != "pose" or kpt_shape is None:
        raise ModelError(f"{path}: not a pose model (metadata task={task!r}, kpt_shape={kpt_shape!r}); "
                         f"export a YOLOv8-Pose model with Ultralytics (appliance train --export)")
    names = _literal(meta, "names", path)
    if isinstance(names, (list, tuple)):
        names = dict(enumerate(names))
    if not isinstance(names, dict) or not names:
        raise ModelError(f"{path}: metadata has no class names ('names')")
    names = {int(k): str(v) for k, v in names.items()}
    stride = int(_literal(meta, "stride", path) or 32)
    imgsz = _literal(meta, "imgsz", path) or [640, 640]
    imgsz = (int(imgsz), int(imgsz)) if isinstance(imgsz, int) else (int(imgsz[0]), int(imgsz[-1]))
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1 or len(outputs) < 1:
        raise ModelError(f"{path}: expected one input and a [B, 4+nc+3K, A] output, "
                         f"got {len(inputs)} input(s), {len(outputs)} output(s)")
    ishape = inputs[0].shape
    if len(ishape) != 4 or ishape[1] not in (3, "3"):
        raise ModelError(f"{path}: input {inputs[0].name} has shape {ishape}, expected [B, 3, H, W]")
    k, d = (int(x) for x in kpt_shape)
    oshape = outputs[0].shape
    want = 4 + len(names) + k * d
    if len(oshape) != 3 or (isinstance(oshape[1], int) and oshape[1] != want):
        raise ModelError(f"{path}: output {outputs[0].name} has shape {oshape}, expected "
                         f"[B, {want}, A] for {len(names)} classes and kpt_shape [{k}, {d}]")
    batch = ishape[0] if isinstance(ishape[0], int) else None
    dynamic = not (isinstance(ishape[2], int) and isinstance(ishape[3], int))
    if not dynamic:
        imgsz = (ishape[2], ishape[3])
    return ModelInfo(path=path, names=names, kpt_shape=(k, d), imgsz=imgsz, stride=stride,
                     batch=batch, dynamic=dynamic, input_name=inputs[0].name)


def make_session(path: Path, providers: Sequence[str], threads: int, spin: bool,
                  trt_shape: tuple[str, int, tuple[int, int]] | None = None, graph: bytes | None = None):
    """An ONNX Runtime session on the providers of ``providers`` that are present, in that order.
    ``graph``: the model's bytes to run instead of the file (graph.py's rewrite of it)."""
    ort = onnxruntime()                 # telemetry off, its logger quiet (detect/runtime.py)

    if not path.is_file():
        raise ModelError(f"{path}: model file not found; set detector.model in the config or export "
                         f"one with `appliance train --export {path}`")
    unknown = [p for p in providers if p not in PROVIDERS]
    if unknown:
        raise ModelError(f"{path}: unknown execution provider(s) {unknown}; choose from {list(PROVIDERS)}")
    available = ort.get_available_providers()
    chosen = [p for p in providers if p in available]
    if not chosen:
        log.warning("none of the execution providers %s is available (have %s): using CPU",
                    list(providers), available)
        chosen = ["CPUExecutionProvider"]
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = log_severity()
    # The memory-pattern planner keeps one arena plan per batch size seen (5 views, 10 windows,
    # ...): 26 MB more at 10 views, for no measurable speed (bench detector).
    opts.enable_mem_pattern = False
    # Nor its CPU arena: it grows in steps of several MB to each new peak (a forced whole pass
    # beside windows) and never gives them back; glibc's malloc reuses what is freed. 10-minute
    # soak, 5 views: RSS 319-330 MB from the 3rd minute, -0.3 MB over the second half; with the
    # arena a step of 8 MB at 6 min (+10 MB over the second half), and over 40 min 317 -> 336 MB
    # with a 7 MB step at 34 min. Same speed (bench pipeline, alternating, two runs each: 22.4
    # and 24.9 frame sets/s at 40.5 / 35.9 ms without, 23.9 and 23.8 at 38.3 / 37.7 ms with).
    opts.enable_cpu_mem_arena = False
    if not spin:
        # Idle pool threads otherwise busy-wait after each op; on 2 cores shared with capture and
        # rendering that spinning costs more than it saves (measured: bench detector --ablation).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    plist: list = []
    for p in chosen:
        if p == "TensorrtExecutionProvider" and trt_shape:
            name, views, (h, w) = trt_shape
            cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "easyvis" / "trt"
            plist.append((p, {"trt_fp16_enable": True, "trt_engine_cache_enable": True,
                              "trt_engine_cache_path": str(cache),
                              "trt_profile_min_shapes": f"{name}:1x3x{h}x{w}",
                              "trt_profile_opt_shapes": f"{name}:{views}x3x{h}x{w}",
                              "trt_profile_max_shapes": f"{name}:{views}x3x{h}x{w}"}))
        else:
            plist.append(p)
    try:
        return ort.InferenceSession(str(path) if graph is None else graph, sess_options=opts, providers=plist)
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf/InvalidGraph types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"{path}: not a readable ONNX model ({first[:300]})") from None
