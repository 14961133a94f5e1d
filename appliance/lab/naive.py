"""The straightforward pipeline: the baseline ``bench pipeline --naive`` measures the product against.

What a first implementation of the paper's flow does, in one thread: every view decoded at full
resolution, the pose model's whole-frame pass over every view of every frame set (with the head
model, so the poses are as good), every configured viewpoint rendered, each JPEG encoded and
published, and only then the next frame set (the fake array skips the frame sets it missed, as a
camera whose buffer overflowed). Same config, same models, same clip: the ratio is what the
product's scheduling (tracking-guided windows, deferred whole frames, the three-thread loop)
buys on this machine.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from drivers.source import EncodedFrame

from appliance.config import ApplianceConfig
from appliance.detect.stage import ModelStage
from appliance.pipeline.build import build_detector, build_rig, build_source
from appliance.publish.messages import pose_message
from appliance.publish.schema import FrameMeta
from appliance.reconstruct.reconstructor import Reconstructor
from appliance.reconstruct.track import Tracker
from appliance.render.novel import NovelViews, load_background


def naive_config(cfg: ApplianceConfig) -> ApplianceConfig:
    """``cfg`` with the detector's scheduling off: a whole-frame pass of every view, every frame set."""
    return cfg.model_copy(update={"detector": cfg.detector.model_copy(
        update={"full_every": 1, "staggered": False, "pose_every": 1, "defer_full": False})})


def run_naive(cfg: ApplianceConfig, duration_s: float, clip=None, publisher=None, on_processed=None) -> dict:
    """Run the straightforward loop for ``duration_s``; frame sets, rates and capture->publish
    latencies. ``on_processed(fs, rec)`` after each frame set (scoring)."""
    cfg = naive_config(cfg)
    rig = build_rig(cfg)
    source, clip = build_source(cfg, clip, realtime=True)
    stage = build_detector(cfg, clip, rig)
    recon, tracker = Reconstructor.from_config(rig, cfg), Tracker.from_config(cfg)
    novel = NovelViews(cfg.render, load_background(cfg.render.background, cfg.resolve))
    quality = [cv2.IMWRITE_JPEG_QUALITY, cfg.render.jpeg_quality]
    latency, arrived, processed = [], 0, 0
    source.open()
    try:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            fs = source.read(timeout_s=0.5)
            if fs is None:
                continue
            arrived += 1
            images = [cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
                      if isinstance(f, EncodedFrame) else None if f is None else f.image for f in fs.frames]
            # one thread: the model on the images decoded here, not the stage's decode pool
            dets = stage.detector.detect(images) if isinstance(stage, ModelStage) else stage.detect_frameset(fs)
            rec = tracker.update(recon(dets, tracker.priors()), fs.capture_ns / 1e9)
            if publisher is not None:
                publisher.publish_pose(pose_message(cfg.box, fs, rec, rig.names))
            for name, img in novel.render(rec, 0):
                jpeg = cv2.imencode(".jpg", img, quality)[1].tobytes()
                if publisher is not None:
                    publisher.publish_view(name, jpeg, FrameMeta(seq=fs.sequence, capture_ns=fs.capture_ns,
                                                                 publish_ns=0, view=name,
                                                                 width=img.shape[1], height=img.shape[0]))
            latency.append((time.monotonic_ns() - fs.capture_ns) / 1e6)
            processed += 1
            if on_processed is not None:
                on_processed(fs, rec)
    finally:
        source.close()
    warm = latency[10:] or latency
    return {"frames_processed": processed, "fps": processed / duration_s, "frames_arrived": arrived,
            "latency_ms": {"median_ms": float(np.median(warm)) if warm else float("nan"),
                           "p99_ms": float(np.percentile(warm, 99)) if warm else float("nan")}}
