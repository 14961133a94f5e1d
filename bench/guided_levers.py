"""The guided detect stage's speed levers, side by side in one run, with what each does to the
published 3D: the config's stage as the daemon runs it (tracker-guided, the head model, the
deferred whole frames) on the fake array's clip, one variant of ``[detector]`` per row, and the
stock Ultralytics predictor on the same frame sets (where ultralytics is importable: run it from
the training venv). All rows take the clip in the same blocks of frame sets, in turn, so they
see the same machine load.

    .venv-train/bin/python bench/guided_levers.py [--sets 300] [-c config/box-5cam.toml] [--variants a,b]
        [--seeds 0 1 ...] [--bounce 90]

Per row: the stage's mean, median and p99 ms a frame set (detect_frameset and observe, not the
reconstruction), its CPU ms (process time, all threads), the crops the head model read twice,
and the published wrist and jaw medians (mm) against the simulator's truth.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.config import load_config  # noqa: E402
from appliance.lab.bench_detector import _stock  # noqa: E402
from appliance.lab.eval_reconstruction import pose_errors, pose_medians, score_poses  # noqa: E402
from appliance.lab.machine import cpu_model  # noqa: E402
from appliance.pipeline.build import build_detector, build_rig  # noqa: E402
from appliance.reconstruct.reconstructor import Reconstructor  # noqa: E402
from appliance.reconstruct.track import Tracker  # noqa: E402
from appliance.sim.clip import render_clip  # noqa: E402
from drivers.fake import clip_frame  # noqa: E402

# name -> the [detector] fields it changes from the config's. "before": this bench's starting
# point (one two-thread session for every call and the head model, a followed crop read twice
# when its wrist moved more than 4 px, the deferred whole frames in observe()); "never": no crop
# read twice (follow_settle_px); "worker": the deferred whole frames on a worker thread beside
# the reconstruction (defer_async); "narrow": calls of 1-2 images
# on a one-thread session and the head model on one thread; "unled": the followed crops where
# the tool was in the last frame set, not where it is heading (follow_lead 0), read again beyond 4 px;
# "export graph": the pose model's graph as exported, not rewritten for the CPU (cpu_graph).
BEFORE = {"narrow_calls": 0, "head_threads": 0, "defer_async": False,
          "follow_settle_px": 4.0, "follow_lead": 0.0}
VARIANTS = {
    "before": BEFORE,
    "never": {**BEFORE, "follow_settle_px": 1000.0},
    "never+narrow": {**BEFORE, "follow_settle_px": 1000.0, "narrow_calls": 2, "head_threads": 1},
    "worker": {**BEFORE, "defer_async": True},
    "worker+never": {**BEFORE, "defer_async": True, "follow_settle_px": 1000.0},
    "unled": {"follow_lead": 0.0, "follow_settle_px": 4.0},
    "lead 0.5 settle 4": {"follow_lead": 0.5, "follow_settle_px": 4.0},
    "lead 1 settle 4": {"follow_lead": 1.0, "follow_settle_px": 4.0},
    "lead 0.3": {"follow_lead": 0.3},
    "export graph": {"cpu_graph": False},
    "shipped": {},
}


class _Set:
    def __init__(self, ims):
        self.images = lambda: ims


class _Row:
    """One variant's stage, reconstruction and tracker, carried through the clip."""

    def __init__(self, cfg, clip, rig, overrides: dict):
        det = cfg.detector.model_copy(update={"type": "onnx", **overrides})
        self.cfg = cfg.model_copy(update={"detector": det})
        self.stage = build_detector(self.cfg, clip, rig)
        self.rec, self.tracker = Reconstructor.from_config(rig, self.cfg), Tracker.from_config(self.cfg)
        self.ms, self.cpu, self.err = [], [], pose_errors()

    def step(self, i: int, ims, fps: float, truth) -> None:
        c0, t0 = time.process_time(), time.perf_counter()
        dets = self.stage.detect_frameset(_Set(ims))
        t1, c1 = time.perf_counter(), time.process_time()
        out = self.tracker.update(self.rec(dets, self.tracker.priors()), i / fps)
        t2, c2 = time.perf_counter(), time.process_time()
        self.stage.observe(out)
        t3, c3 = time.perf_counter(), time.process_time()
        self.ms.append((t1 - t0 + t3 - t2) * 1e3)
        self.cpu.append((c1 - c0 + c3 - c2) * 1e3)
        score_poses(out, truth, self.err)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", "-c", default=str(REPO / "config" / "box-5cam.toml"))
    p.add_argument("--sets", type=int, default=300)
    p.add_argument("--block", type=int, default=30)
    p.add_argument("--variants", default="", help="comma-separated names (default: all)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="the simulator's seeds ([sim] seed: the task's motion), a clip each, one after the other")
    p.add_argument("--head-model", default="", help="also the shipped variant with this head model (ONNX)")
    p.add_argument("--bounce", type=int, default=0, metavar="N",
                   help="play the clip's first N frames forward and back, as the daemon's fake array "
                        "plays source.fake.clip_frames (0: the clip straight through)")
    p.add_argument("--out", default="")
    args = p.parse_args()
    if args.head_model:
        VARIANTS[f"shipped, head {Path(args.head_model).name}"] = {"head_model": str(Path(args.head_model).resolve())}
    base = load_config(args.config)
    names = [n for n in VARIANTS if not args.variants or n in args.variants.split(",") or n.startswith("shipped, head")]
    runs = [run(base.model_copy(update={"sim": base.sim.model_copy(update={"seed": seed})}), names, args)
            for seed in args.seeds]
    result = {"config": args.config, "sets": args.sets, "seeds": args.seeds, "cpu": cpu_model(), "runs": runs}
    print(f"guided stage levers: {args.config}, {len(args.seeds)} clip(s) of {args.sets} frame sets, {cpu_model()}, "
          f"load {runs[0]['load_before']:.2f} -> {runs[-1]['load_after']:.2f}")
    print(f"{'':<40}{'mean':>7}{'median':>8}{'p99':>7}{'CPU':>7}{'x stock':>9}{'again':>7}{'poses':>7}"
          f"{'wrist':>7}{'jaw':>6}")
    for n in names:
        rows = [r["rows"][n] for r in runs]
        ms = np.concatenate([r["ms"] for r in rows])
        sm = np.concatenate([r["stock_ms"] for r in runs]) if all(r["stock_ms"] is not None for r in runs) else None
        err = {k: sum((r["err"][k] for r in rows), []) for k in rows[0]["err"]}
        med = pose_medians(err)
        xs = f"{sm.mean() / ms.mean():9.2f}" if sm is not None else f"{'-':>9}"
        cpu = np.mean([r["cpu_mean_ms"] for r in rows])
        result.setdefault("summary", {})[n] = {
            "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "cpu_mean_ms": float(cpu), "x_stock": float(sm.mean() / ms.mean()) if sm is not None else None,
            "read_again": sum(r["counters"].get("read_again", 0) for r in rows), **med}
        print(f"{n:<40}{ms.mean():7.2f}{np.median(ms):8.2f}{np.percentile(ms, 99):7.2f}{cpu:7.2f}{xs}"
              f"{sum(r['counters'].get('read_again', 0) for r in rows):7d}{med['tool_poses']:7d}"
              f"{med['wrist_median']:7.2f}{med['jaw_median']:6.2f}")
    if runs[0]["stock_ms"] is not None:
        sm = np.concatenate([r["stock_ms"] for r in runs])
        print(f"{'stock predict(), every view whole':<40}{sm.mean():7.2f}{np.median(sm):8.2f}{np.percentile(sm, 99):7.2f}"
              f"{np.mean([r['stock_cpu_mean_ms'] for r in runs]):7.2f}")
    else:
        print(runs[0]["stock"])
    if args.out:
        for r in runs:      # the per-frame-set lists stay out of the file
            r.pop("stock_ms")
            for row in r["rows"].values():
                row.pop("ms"), row.pop("err")
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


def run(cfg, names: list[str], args) -> dict:
    """One clip (the config's sim seed): every variant and the stock predictor in turn, block by
    block. Per variant its frame-set times (ms, past the first frame sets' search) and pose errors."""
    clip = render_clip(cfg, frames=args.bounce or args.sets)
    # frame set i shows clip frame order[i] (bounced like the fake array's replay)
    order = ([clip_frame(i, len(clip.jpegs), True) for i in range(args.sets)] if args.bounce
             else list(range(min(args.sets, len(clip.jpegs)))))
    rig = build_rig(cfg)
    rows = {n: _Row(cfg, clip, rig, VARIANTS[n]) for n in names}
    first = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in clip.jpegs[0]]
    det = rows[names[0]].stage.detector
    stock, why = _stock(cfg.resolve(cfg.detector.model), first, tuple(det.input_hw),
                        cfg.detector.conf_threshold, cfg.detector.iou_threshold)
    for _ in range(10):
        stock and stock(first)
    stock_ms, stock_cpu = [], []
    sets = len(order)
    load0 = os.getloadavg()[0]
    for start in range(0, sets, args.block):
        idx = range(start, min(start + args.block, sets))
        frames = {i: [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in clip.jpegs[order[i]]]
                  for i in idx}
        for row in rows.values():
            time.sleep(0.2)
            for i in idx:
                row.step(i, frames[i], clip.fps, clip.truths[order[i]])
        if stock:
            time.sleep(0.2)
            for i in idx:
                c0, t0 = time.process_time(), time.perf_counter()
                stock(frames[i])
                stock_ms.append((time.perf_counter() - t0) * 1e3)
                stock_cpu.append((time.process_time() - c0) * 1e3)
    skip = 10          # the first frame sets search for the tool: every view's whole frame
    out = {"seed": cfg.sim.seed, "load_before": load0, "load_after": os.getloadavg()[0], "rows": {},
           "stock_ms": np.asarray(stock_ms[skip:]) if stock else None, "stock": why,
           "stock_cpu_mean_ms": float(np.mean(stock_cpu[skip:])) if stock else None}
    for n, row in rows.items():
        out["rows"][n] = {"ms": np.asarray(row.ms[skip:]), "cpu_mean_ms": float(np.mean(row.cpu[skip:])),
                          "counters": row.stage.counters(), "err": row.err}
    return out


if __name__ == "__main__":
    sys.exit(main())
