"""The model checks: does the configured detector load (or the oracle stand in for it), on the
configured execution provider, and does one frame set's detection fit in pipeline.budget_ms.
"""
from __future__ import annotations

import time

import numpy as np

from appliance.config import ApplianceConfig
from appliance.tools.doctor.checks import FAIL, PASS, SKIP, SPEED_RUNS, WARN, Capture, Check


def _model(cfg: ApplianceConfig, clip, cap: Capture | None, rig=None):
    """(checks, detection stage or None, why there is none / which stage it is)."""
    from appliance.detect.stage import ModelStage
    from appliance.sim.oracle import OracleStage

    fake = cfg.source.type == "fake" and clip is not None
    if cfg.detector.type == "oracle":
        if not fake:
            return [Check("model", FAIL, 'detector.type = "oracle" needs source.type = "fake" (it reads '
                          "the simulator's ground truth)", 'set detector.type = "onnx"'),
                    Check("model.speed", SKIP, "no model")], None, "oracle needs the fake source"
        return [Check("model", PASS, "detector.type = oracle: the simulator's ground truth, no model"),
                Check("model.speed", SKIP, "no model (oracle)")], OracleStage(clip), "oracle"
    from appliance.detect.model import Detector
    from appliance.errors import ModelError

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
                  + (f"; head model {det.head.path.name}" if det.head else "") + f"; graph: {det.graph}")
        data = {"path": str(det.path), "provider": det.provider, "input_hw": list(det.input_hw),
                "graph": det.graph,
                "head_model": str(det.head.path) if det.head else None}
        if det.provider != want:
            model = Check("model", WARN, detail + f" (configured {want})",
                          f"install the runtime for {want} (onnxruntime-gpu, CUDA / TensorRT) or list "
                          f"CPUExecutionProvider first in detector.providers", data)
        else:
            model = Check("model", PASS, detail, data=data)
        return [model, *_head(cfg, det), _speed(cfg, stage, cap, rig)], stage, ""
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


def _speed(cfg: ApplianceConfig, stage, cap: Capture | None, rig=None) -> Check:
    """Does detection keep up with pipeline.budget_ms? With detector.full_every > 1 the daemon
    runs the whole frame of each view only every so often and follows the tools between (guided.py),
    so a whole pass of every view, which it needs only when it has lost track, is its worst case,
    not its cost: the guided stage is timed over the capture's consecutive frame sets, tracked."""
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
    whole, budget = float(np.median(times)), cfg.pipeline.budget_ms
    views = sum(f is not None for f in fs.frames)
    data = {"detect_ms": round(whole, 2), "whole_pass_ms": round(whole, 2), "budget_ms": budget}
    ms, detail = whole, f"detect {whole:.0f} ms for {views} views"
    if cfg.detector.full_every > 1 and rig is not None and cap is not None and len(cap.run) >= 4:
        fps = min((c.fps for c in cap.cameras), default=0.0) or 30.0
        times, g = _guided_ms(cfg, stage.detector, rig, cap.run, fps)
        mean, p90, n = float(np.mean(times)), float(np.percentile(times, 90)), len(times)
        ms = mean
        data.update(detect_ms=round(mean, 2), detect_p90_ms=round(p90, 2), frame_sets=n,
                    full_passes=g.full_passes, window_passes=g.window_passes)
        detail = (f"detect {mean:.0f} ms a frame set on average, p90 {p90:.0f} ms ({n} frame sets as the daemon "
                  f"runs them: each view's whole frame once in {cfg.detector.full_every}, the tools followed "
                  f"between); a whole pass of {views} views {whole:.0f} ms")
    detail += f" (pipeline.budget_ms {budget:g} a frame set)"
    if ms <= budget:
        return Check("model.speed", PASS, detail, data=data)
    return Check("model.speed", WARN if ms <= 2 * budget else FAIL, detail,
                 "use a GPU provider or a smaller model (appliance train --scale t --imgsz 320), "
                 "or raise pipeline.budget_ms", data)


def _guided_ms(cfg: ApplianceConfig, det, rig, run: list, fps: float) -> tuple[list[float], object]:
    """The ms of the guided stage's detect_frameset and observe (the deferred whole frames) per
    frame set, over ``run`` forwards then backwards (no jump for the tracker), after the first;
    and the stage, with its pass counts."""
    from appliance.reconstruct.reconstructor import Reconstructor
    from appliance.detect.guided import GuidedStage
    from appliance.reconstruct.track import Tracker

    g = GuidedStage.from_config(cfg.detector, det, rig, cfg.reconstruct.min_views,
                                confirm_sets=cfg.reconstruct.confirm_sets)   # as build_detector
    rec, tracker = Reconstructor.from_config(rig, cfg), Tracker.from_config(cfg)
    order = list(range(len(run))) + list(range(len(run) - 2, -1, -1))
    times = []
    for i, k in enumerate(order):
        t0 = time.perf_counter()
        dets = g.detect_frameset(run[k])
        t1 = time.perf_counter()
        r = tracker.update(rec(dets, tracker.priors()), i / fps)
        t2 = time.perf_counter()
        g.observe(r)
        if i:
            times.append((t1 - t0 + time.perf_counter() - t2) * 1e3)
    return times, g
