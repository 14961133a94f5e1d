"""The model checks: does the configured detector load (or the oracle stand in for it), on the
configured execution provider, and does one frame set's detection fit in pipeline.budget_ms.
"""
from __future__ import annotations

import time

import numpy as np

from ..config import ApplianceConfig
from .checks import FAIL, PASS, SKIP, SPEED_RUNS, WARN, Capture, Check


def _model(cfg: ApplianceConfig, clip, cap: Capture | None):
    """(checks, detection stage or None, why there is none / which stage it is)."""
    from ..runtime import ModelStage, OracleStage

    fake = cfg.source.type == "fake" and clip is not None
    if cfg.detector.type == "oracle":
        if not fake:
            return [Check("model", FAIL, 'detector.type = "oracle" needs source.type = "fake" (it reads '
                          "the simulator's ground truth)", 'set detector.type = "onnx"'),
                    Check("model.speed", SKIP, "no model")], None, "oracle needs the fake source"
        return [Check("model", PASS, "detector.type = oracle: the simulator's ground truth, no model"),
                Check("model.speed", SKIP, "no model (oracle)")], OracleStage(clip), "oracle"
    from ..detect import Detector
    from ..errors import ModelError

    try:
        det = Detector.from_config(cfg.detector, cfg.resolve)
    except ModelError as exc:
        why = str(exc)
    except Exception as exc:    # onnxruntime missing or broken
        why = f"{type(exc).__name__}: {exc}"
    else:
        stage = ModelStage(det)
        want = cfg.detector.providers[0]
        info = det.info
        detail = (f"{det.path.name}: {info.nc} classes ({', '.join(info.names[i] for i in sorted(info.names))}), "
                  f"{det.nk} keypoints, input {det.input_hw[0]}x{det.input_hw[1]}, {det.provider}"
                  + (f"; head model {det.head.path.name}" if det.head else ""))
        data = {"path": str(det.path), "provider": det.provider, "input_hw": list(det.input_hw),
                "head_model": str(det.head.path) if det.head else None}
        if det.provider != want:
            model = Check("model", WARN, detail + f" (configured {want})",
                          f"install the runtime for {want} (onnxruntime-gpu, CUDA / TensorRT) or list "
                          f"CPUExecutionProvider first in detector.providers", data)
        else:
            model = Check("model", PASS, detail, data=data)
        return [model, *_head(cfg, det), _speed(cfg, stage, cap)], stage, ""
    fail = Check("model", FAIL, why, "set detector.model to an exported YOLOv8-Pose ONNX "
                 "(`appliance train --export FILE`)")
    if fake:
        return ([fail, Check("model.speed", SKIP, "no model")], OracleStage(clip),
                "oracle: the simulator's ground truth, as the model did not load")
    return [fail, Check("model.speed", SKIP, "no model")], None, "the model did not load"


def _head(cfg: ApplianceConfig, det) -> list[Check]:
    """The head model's crops, and whether it can say that a followed head has gone (its peaks
    output): without it, between full passes, a withdrawn tool leaves phantom poses where it was
    (models/README.md, "Following a withdrawn tool"). No line without a head model."""
    if det.head is None:
        return []
    g, name = det.head.geometry, det.head.path.name
    crops = "native-resolution crops" if g.jaw_px is None else f"crops scaled to a {g.jaw_px:g} px jaw reach"
    follows = cfg.detector.full_every > 1 and cfg.detector.pose_every != 1
    data = {"path": str(det.head.path), "peaks": det.head.has_peaks, "follows": follows}
    if det.head.has_peaks or not follows:
        why = ("a lost head stops being followed" if det.head.has_peaks
               else "no peaks output; it follows no tool alone here (detector.pose_every = 1)")
        return [Check("model.head", PASS, f"{name}: {crops}; {why}", data=data)]
    return [Check("model.head", WARN, f"{name}: {crops}; no peaks output, so a tool withdrawn between full "
                  f"passes leaves phantom poses for up to {cfg.detector.full_every} frame sets",
                  "retrain it with `appliance train-head` (it adds the peaks output), or use the shipped "
                  "models/easyvis-head.onnx", data)]


def _speed(cfg: ApplianceConfig, stage, cap: Capture | None) -> Check:
    from drivers.sync import make_frameset
    from drivers.source import Frame

    if cap and cap.samples:
        fs = max(cap.samples, key=lambda s: sum(f is not None for f in s.frames))
    elif cap and cap.cameras:
        frames = [Frame(c.name, np.full((c.height, c.width, 3), 114, np.uint8), 0, 0) for c in cap.cameras]
        fs = make_frameset(0, [c.name for c in cap.cameras], frames)
    else:
        return Check("model.speed", SKIP, "no cameras to size the input")
    stage.detect_frameset(fs)           # the first run allocates; the pipeline warms up too
    times = []
    for _ in range(SPEED_RUNS):
        t0 = time.perf_counter()
        stage.detect_frameset(fs)
        times.append((time.perf_counter() - t0) * 1e3)
    ms, budget = float(np.median(times)), cfg.pipeline.budget_ms
    views = sum(f is not None for f in fs.frames)
    data = {"detect_ms": round(ms, 2), "budget_ms": budget}
    detail = f"detect {ms:.0f} ms for {views} views (pipeline.budget_ms {budget:g} a frame set)"
    if ms <= budget:
        return Check("model.speed", PASS, detail, data=data)
    return Check("model.speed", WARN if ms <= 2 * budget else FAIL, detail,
                 "use a GPU provider or a smaller model (appliance train --scale t --imgsz 320), "
                 "or raise pipeline.budget_ms", data)
