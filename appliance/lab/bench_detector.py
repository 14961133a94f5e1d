"""``appliance bench detector``: raw 5-view frame sets -> per-view detections, ours vs the stock predictor.

Both run the same ONNX model on the same frames in one process, in alternating
blocks of frame sets so that both see the same machine load. Ours is
``appliance.detect.model.Detector`` (one rectangular batch for all views,
preallocated, numpy decode); the stock one is Ultralytics' ``YOLO.predict``
on a list of the views (only where ultralytics is importable: run from the
training venv, ``.venv-train/bin/appliance bench detector``).
"""
from __future__ import annotations

import importlib.util
import os
import time
from pathlib import Path

import numpy as np

from appliance.errors import ApplianceError
from appliance.lab.machine import cpu_model
from appliance.skeleton import GRASPER


def load_views(data: Path, views: int = 5, variant: str = "S4") -> list[np.ndarray]:
    """``views`` 640x480 BGR frames from the dataset's validation variant (a stand-in for one frame set)."""
    import cv2

    files = sorted((data / "images" / variant).glob("*.jpg"))[:views]
    if len(files) < views:
        raise ApplianceError(f"{data / 'images' / variant}: need {views} images for a frame set, found "
                             f"{len(files)}; make the dataset with `appliance dataset synth`")
    return [cv2.imread(str(f)) for f in files]


def _stats(ms: list[float], cpu_ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean()), "cpu_median_ms": float(np.median(cpu_ms)), "n": int(a.size)}


def _stock(model: Path, ims, input_hw, conf: float, iou: float):
    """A callable running Ultralytics' predictor on the views, or the reason it is skipped."""
    if importlib.util.find_spec("ultralytics") is None:
        return None, ("skipped: ultralytics is not importable here; run the bench from the training venv "
                      "(`pip install .[train]`, e.g. `.venv-train/bin/appliance bench detector`) to get "
                      "the side-by-side with its stock predict()")
    os.environ.setdefault("YOLO_OFFLINE", "1")
    from ultralytics import YOLO

    yolo = YOLO(str(model), task="pose")
    kw = dict(imgsz=list(input_hw), conf=conf, iou=iou, device="cpu", verbose=False, batch=len(ims))

    def run(frames):
        res = yolo.predict(frames, **kw)
        # What the appliance needs from it: boxes and keypoints in image px, as numpy.
        return [(r.boxes.xyxy.numpy(), r.keypoints.data.numpy()) for r in res]

    return run, None


def bench(model: Path, data: Path, sets: int = 300, views: int = 5, threads: int = 2, warmup: int = 10,
          conf: float = 0.35, iou: float = 0.6, stock: bool = True, ablation: bool = False,
          block: int = 30, window_hw: tuple[int, int] | None = None, full_every: int = 1,
          refine: bool = False, head_model: Path | None = None,
          input_hw: tuple[int, int] | None = None) -> dict:
    """Median and p99 per frame set for ours (with a stage breakdown) and, if available, the stock predictor.

    Also ours with the refine pass, and the window pass of tracker-guided detection
    alone: one window per view (one grasper in the box) where the full pass found it."""
    from appliance.detect.model import Detector

    ims = load_views(data, views)
    size = {"input_hw": input_hw} if input_hw else {}    # the config's full pass (stock gets it too)
    det = Detector(model, threads=threads, conf_threshold=conf, iou_threshold=iou, **size)
    refined = Detector(model, threads=threads, conf_threshold=conf, iou_threshold=iou, refine=True,
                       window_hw=window_hw, **size)
    centres = []
    for v, dets in enumerate(det.detect(ims)):
        tools = sorted((d for d in dets if d.cls == GRASPER), key=lambda d: -d.score)
        b = tools[0].box if tools else (0, 0, ims[v].shape[1], ims[v].shape[0])
        centres.append((v, (b[0] + b[2]) / 2, (b[1] + b[3]) / 2))
    # the export's graph as it is, beside ours rewritten for the CPU (detect/graph.py)
    export = Detector(model, threads=threads, conf_threshold=conf, iou_threshold=iou, cpu_graph=False, **size)
    runs = {"ours": det.detect, "ours_export": export.detect, "ours_refine": refined.detect,
            "windows": lambda frames: refined.detect_windows(frames, centres)}
    if head_model:   # the full pass and then the head model on every grasper it found
        runs["ours_head"] = Detector(model, threads=threads, conf_threshold=conf, iou_threshold=iou,
                                     head_model=head_model, **size).detect
    result: dict = {"model": str(model), "views": views, "frame": list(ims[0].shape[:2]),
                    "input": list(det.input_hw), "window": list(refined.window_hw), "full_every": full_every,
                    "threads": threads, "provider": det.provider, "graph": det.graph,
                    "cpu_count": os.cpu_count(), "load_avg_1m_before": os.getloadavg()[0]}
    if stock:
        fn, why = _stock(model, ims, det.input_hw, conf, iou)
        if fn:
            runs["stock"] = fn
        else:
            result["stock"] = why
    if ablation:  # what each idea buys: a rectangular input, one batch, no spinning
        sq = Detector(model, threads=threads, conf_threshold=conf, iou_threshold=iou,
                      input_hw=(max(det.input_hw),) * 2)
        runs["ours_square"] = sq.detect
        runs["ours_spinning"] = Detector(model, threads=threads, conf_threshold=conf, iou_threshold=iou,
                                         spin=True).detect
        runs["ours_per_view"] = lambda frames: [det.detect([f])[0] for f in frames]
        # Not one call: two 1-thread sessions on halves of the views, in parallel (a candidate for later).
        from concurrent.futures import ThreadPoolExecutor

        halves = [Detector(model, threads=1, conf_threshold=conf, iou_threshold=iou) for _ in range(2)]
        pool = ThreadPoolExecutor(1)
        cut = (len(ims) + 1) // 2

        def split(frames):
            first = pool.submit(halves[0].detect, frames[:cut])
            rest = halves[1].detect(frames[cut:])
            return first.result() + rest

        runs["two_sessions"] = split
    for fn in runs.values():
        for _ in range(warmup):
            fn(ims)
    times: dict[str, list[float]] = {k: [] for k in runs}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    # Alternate blocks of frame sets, so both see the same load over the run. Not set by set: the
    # stock session's spinning threads (and torch's) would steal the next run's first milliseconds.
    done = 0
    while done < sets:
        n = min(block, sets - done)
        for name, fn in runs.items():
            time.sleep(0.2)
            for _ in range(n):
                c0, t0 = time.process_time(), time.perf_counter()
                fn(ims)
                times[name].append((time.perf_counter() - t0) * 1e3)
                cpu[name].append((time.process_time() - c0) * 1e3)
        done += n
    stages: dict[str, list[float]] = {"letterbox": [], "inference": [], "decode": []}
    time.sleep(0.2)
    for _ in range(min(sets, 50)):  # where ours spends its time
        t0 = time.perf_counter()
        det._ensure_batch(len(ims))
        boxes = [det._fill(i, im) for i, im in enumerate(ims)]
        t1 = time.perf_counter()
        raw = det._infer(len(ims))
        t2 = time.perf_counter()
        for i in range(len(ims)):
            det._decode(raw[i], boxes[i])
        t3 = time.perf_counter()
        for k, a, b in (("letterbox", t0, t1), ("inference", t1, t2), ("decode", t2, t3)):
            stages[k].append((b - a) * 1e3)
    for name, ms in times.items():
        result[name] = _stats(ms, cpu[name])
    result["ours_stages_median_ms"] = {k: float(np.median(v)) for k, v in stages.items()}
    result["detections_per_set"] = sum(len(v) for v in det.detect(ims))
    # tracker-guided: one full pass (with refine if configured) every full_every frame sets,
    # windows between
    n = max(1, full_every)
    result["guided_refine"] = refine
    result["guided_mean_ms"] = (result["ours_refine" if refine else "ours"]["median_ms"]
                                + (n - 1) * result["windows"]["median_ms"]) / n
    if "stock" in times:
        result["speedup_median"] = result["stock"]["median_ms"] / result["ours"]["median_ms"]
        result["speedup_guided"] = result["stock"]["median_ms"] / result["guided_mean_ms"]
    result["export_over_ours"] = result["ours_export"]["median_ms"] / result["ours"]["median_ms"]
    result["load_avg_1m_after"] = os.getloadavg()[0]
    return result


def bench_guided(cfg, sets: int = 300, block: int = 30, stock: bool = True) -> dict:
    """The config's detect stage as the daemon runs it (tracker-guided, the head model, the
    reconstruction and tracker placing its windows; those two not timed, and the whole frames
    that ``detector.defer_full`` leaves for after the pose timed with it: "guided"; without them,
    what the latency sees: "guided_before_pose") on the fake array's
    clip, frame set after frame set, against the stock predictor on the same frame sets, in
    alternating blocks. Mean and median per frame set: the guided cost varies from one frame
    set to the next (a full pass, windows, the head model alone), so the mean is what a
    sustained rate sees."""
    import cv2

    from appliance.reconstruct.reconstructor import Reconstructor
    from appliance.pipeline.build import build_detector, build_rig
    from appliance.sim.clip import render_clip
    from appliance.reconstruct.track import Tracker

    clip = render_clip(cfg, frames=sets)
    rig = build_rig(cfg)
    frames = [[cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in fs] for fs in clip.jpegs[:sets]]
    stage = build_detector(cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"type": "onnx"})}),
                           clip, rig)
    rec, tracker = Reconstructor.from_config(rig, cfg), Tracker.from_config(cfg)
    det = getattr(stage, "detector", None)
    runs: dict = {}
    out: dict = {"views": len(rig), "sets": len(frames), "stage": type(stage).__name__}
    if stock:
        fn, why = _stock(cfg.resolve(cfg.detector.model), frames[0], tuple(det.input_hw) if det else (256, 320),
                         cfg.detector.conf_threshold, cfg.detector.iou_threshold)
        if fn:
            runs["stock"] = fn
        else:
            out["stock"] = why

    class _Set:
        def __init__(self, ims):
            self.images = lambda: ims

    def guided(i):
        dets = stage.detect_frameset(_Set(frames[i]))
        return dets

    for i in range(min(10, len(frames))):   # warm both up; then start the clip from its first frame set again
        for fn in runs.values():
            fn(frames[i])
    times: dict[str, list[float]] = {"guided": [], "guided_before_pose": [], **{k: [] for k in runs}}
    cpu: dict[str, list[float]] = {k: [] for k in times}
    for start in range(0, len(frames), block):
        idx = range(start, min(start + block, len(frames)))
        time.sleep(0.2)
        for i in idx:
            c0, t0 = time.process_time(), time.perf_counter()
            dets = guided(i)
            t1, c1 = time.perf_counter(), time.process_time()
            r = tracker.update(rec(dets, tracker.priors()), i / clip.fps)
            t2, c2 = time.perf_counter(), time.process_time()
            stage.observe(r)    # with detector.defer_full, the whole frames left for after the pose
            t3, c3 = time.perf_counter(), time.process_time()
            times["guided"].append((t1 - t0 + t3 - t2) * 1e3)
            cpu["guided"].append((c1 - c0 + c3 - c2) * 1e3)
            times["guided_before_pose"].append((t1 - t0) * 1e3)
            cpu["guided_before_pose"].append((c1 - c0) * 1e3)
        for name, fn in runs.items():
            time.sleep(0.2)
            for i in idx:
                c0, t0 = time.process_time(), time.perf_counter()
                fn(frames[i])
                times[name].append((time.perf_counter() - t0) * 1e3)
                cpu[name].append((time.process_time() - c0) * 1e3)
    for name, ms in times.items():
        out[name] = _stats(ms, cpu[name])
    out["passes"] = {k: n for k, n in stage.counters().items() if k in ("full", "windows", "search", "followed")}
    if "stock" in times:
        out["speedup_mean"] = out["stock"]["mean_ms"] / out["guided"]["mean_ms"]
        out["speedup_median"] = out["stock"]["median_ms"] / out["guided"]["median_ms"]
    return out


def report_guided(g: dict) -> str:
    lines = [f"on the fake array's clip ({g['sets']} frame sets of {g['views']} views, tracked; {g['stage']}):",
             f"{'':<19}{'mean':>9}{'median':>9}{'p99':>9}  ms per frame set"]
    for name in ("guided", "guided_before_pose", "stock"):
        v = g.get(name)
        if isinstance(v, dict):
            lines.append(f"{name:<19}{v['mean_ms']:9.1f}{v['median_ms']:9.1f}{v['p99_ms']:9.1f}")
        elif isinstance(v, str):
            lines.append(f"{name:<19}{v}")
    if g.get("passes"):
        lines.append("guided passes: " + ", ".join(f"{k} {v}" for k, v in g["passes"].items()))
    if "speedup_mean" in g:
        lines.append(f"guided is {g['speedup_mean']:.2f}x faster than the stock predictor on average "
                     f"({g['speedup_median']:.2f}x by the median)")
    return "\n".join(lines)


def report(r: dict) -> str:
    lines = [f"detector bench: {r['views']} views of {r['frame'][1]}x{r['frame'][0]} -> input "
             f"{r['input'][0]}x{r['input'][1]}, {r['provider']}, {r['threads']} threads, "
             f"{r['cpu_count']} CPUs ({cpu_model()}), load {r['load_avg_1m_before']:.1f}", f"{'':<14}{'median':>9}{'p99':>9}{'CPU':>9}  ms per frame set (CPU: process time, all threads)"]
    for name in ("ours", "ours_export", "ours_head", "ours_refine", "windows", "stock", "ours_square", "ours_per_view", "ours_spinning",
                 "two_sessions"):
        v = r.get(name)
        if isinstance(v, dict):
            lines.append(f"{name:<14}{v['median_ms']:9.1f}{v['p99_ms']:9.1f}{v['cpu_median_ms']:9.1f}")
        elif isinstance(v, str):
            lines.append(f"{name:<14}{v}")
    lines.append(f"graph: ours {r['graph']}; ours_export the export's as it is")
    s = r["ours_stages_median_ms"]
    lines.append(f"ours by stage (median): letterbox {s['letterbox']:.1f}, inference {s['inference']:.1f}, "
                 f"decode {s['decode']:.1f} ms")
    w = r["window"]
    lines.append(f"refine and windows: {w[0]}x{w[1]} native-resolution windows, one per view; guided "
                 f"(a full pass{' with refine' if r.get('guided_refine') else ''} every {r['full_every']} "
                 f"frame sets, windows between): "
                 f"{r['guided_mean_ms']:.1f} ms per frame set on average")
    if "speedup_median" in r:
        lines.append(f"ours is {r['speedup_median']:.2f}x faster than the stock predictor (median); "
                     f"guided {r['speedup_guided']:.2f}x")
    if "export_over_ours" in r:
        lines.append(f"ours is {r['export_over_ours']:.2f}x faster than ours on the export's graph (median)")
    return "\n".join(lines)
