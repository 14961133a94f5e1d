"""Detector modes on the fake array's clip: 3D accuracy against the simulator's truth and
the detect stage's time, side by side in one run.

    .venv/bin/python bench/detect_modes.py [--model models/easyvis-pose.onnx] [--frames 90] [-c config/box-10cam.toml]

Modes: full passes (with and without the refine pass), tracker-guided (a full pass
every N frame sets, windows between; appliance/guided.py) with two window sizes,
staggered full passes, and another full-pass input. The reconstruction is the
config's (its trocar ports and jaw model too), and so is the head model. Per mode: full and window passes run, tracked tools
per frame set (the clip has one), phantoms (live poses, not held ones, whose wrist is more
than 15 mm from every true wrist), median 3D error of the jaw tips and wrist (mm) and
of the shaft direction (degrees), the correlation of the measured jaw opening with the true
one (r), detect time median and p90 (ms). The config's views, 640x480.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.config import load_config  # noqa: E402
from appliance.detect.model import Detector  # noqa: E402
from appliance.detect.guided import GuidedStage  # noqa: E402
from appliance.reconstruct.reconstructor import Reconstructor  # noqa: E402
from appliance.detect.stage import ModelStage  # noqa: E402
from appliance.pipeline.build import build_rig  # noqa: E402
from appliance.sim.clip import render_clip  # noqa: E402
from appliance.reconstruct.track import Tracker  # noqa: E402

# (name, full_every (negative: staggered), window, refine, input[, max_windows[, pose_every]])
MODES = [
    ("full", 1, None, False, None),
    ("full+refine 160x224", 1, (160, 224), True, None),
    ("guided 4 160x224", 4, (160, 224), False, None),
    ("guided 4 160x224 refine", 4, (160, 224), True, None),
    ("guided 4 128x192", 4, (128, 192), False, None),
    ("guided 6 160x224", 6, (160, 224), False, None),
    ("guided 8 160x224", 8, (160, 224), False, None),
    ("guided 4 160x224 input 224x288", 4, (160, 224), False, (224, 288)),
    ("staggered 4 160x224", -4, (160, 224), False, None),
    ("staggered 3 160x224", -3, (160, 224), False, None),
    ("staggered 4 160x224 input 224x288", -4, (160, 224), False, (224, 288)),
    ("staggered 3 160x224 input 224x288", -3, (160, 224), False, (224, 288)),
    ("staggered 6 160x224 input 224x288", -6, (160, 224), False, (224, 288)),
    ("staggered 8 160x224 input 224x288", -8, (160, 224), False, (224, 288)),
    ("staggered 4 160x224 input 224x288 max 3 windows", -4, (160, 224), False, (224, 288), 3),
    ("staggered 4 160x224 input 224x288 max 4 windows", -4, (160, 224), False, (224, 288), 4),
    ("staggered 4 160x224 input 224x288 max 5 windows", -4, (160, 224), False, (224, 288), 5),
    ("staggered 4 160x224 input 224x288 max 6 windows", -4, (160, 224), False, (224, 288), 6),
    ("staggered 4 160x224 input 224x288 max 8 windows", -4, (160, 224), False, (224, 288), 8),
    ("staggered 6 160x224 input 224x288 max 6 windows", -6, (160, 224), False, (224, 288), 6),
    # with the head model the pose model need only find the head: smaller inputs
    ("staggered 4 128x192 input 224x288", -4, (128, 192), False, (224, 288)),
    ("staggered 4 160x224 input 192x256", -4, (160, 224), False, (192, 256)),
    ("staggered 4 128x192 input 192x256", -4, (128, 192), False, (192, 256)),
    ("staggered 6 128x192 input 224x288", -6, (128, 192), False, (224, 288)),
    ("staggered 4 128x192 input 224x288 max 6 windows", -4, (128, 192), False, (224, 288), 6),
    ("staggered 4 128x192 input 192x256 max 6 windows", -4, (128, 192), False, (192, 256), 6),
    ("staggered 4 160x224 input 192x256 max 6 windows", -4, (160, 224), False, (192, 256), 6),
    ("staggered 4 160x224 input 192x256 max 2 windows", -4, (160, 224), False, (192, 256), 2),
    ("staggered 4 160x224 input 192x256 max 3 windows", -4, (160, 224), False, (192, 256), 3),
    ("staggered 4 160x224 input 192x256 max 4 windows", -4, (160, 224), False, (192, 256), 4),
    # between full passes the head model alone, the pose model's window every 2nd frame set / never
    ("staggered 4 input 192x256 pose windows every 2", -4, (160, 224), False, (192, 256), 0, 2),
    ("staggered 4 input 192x256 pose windows never", -4, (160, 224), False, (192, 256), 0, 0),
    ("staggered 4 input 192x256 max 6 windows pose windows every 2", -4, (160, 224), False, (192, 256), 6, 2),
    ("staggered 4 input 192x256 max 6 windows pose windows never", -4, (160, 224), False, (192, 256), 6, 0),
    # fewer whole frames between: a 5-view frame set then has at most one (full_every 5)
    ("staggered 5 input 192x256 pose windows never", -5, (160, 224), False, (192, 256), 0, 0),
    ("staggered 6 input 192x256 pose windows never", -6, (160, 224), False, (192, 256), 0, 0),
    ("staggered 8 input 192x256 pose windows never", -8, (160, 224), False, (192, 256), 0, 0),
    # the whole frames after the pose is out (detector.defer_full): the time detect takes on
    # the latency's path, and then observe's
    ("staggered 8 input 192x256 pose windows never deferred", -8, (160, 224), False, (192, 256), 0, 0, True),
]


PHANTOM_MM = 15.0   # a live pose's wrist farther than this from every true wrist is a phantom


def _corr(pairs) -> float:
    """Pearson correlation of (measured, true) pairs that are both finite; NaN if too few."""
    a = np.array([p for p in pairs if np.isfinite(p).all()], float).reshape(-1, 2)
    return float(np.corrcoef(a.T)[0, 1]) if len(a) > 2 and a.std(axis=0).min() > 0 else float("nan")


def _errors(tool, truth) -> tuple[float, float, float]:
    g = truth[np.argmin([np.nanmean(np.linalg.norm(t - tool.keypoints_mm, axis=1)) for t in truth])]
    k = tool.keypoints_mm
    jaw = min(np.linalg.norm(k[0] - g[0]) + np.linalg.norm(k[1] - g[1]),
              np.linalg.norm(k[0] - g[1]) + np.linalg.norm(k[1] - g[0])) / 2
    axis = (g[2] - g[3]) / np.linalg.norm(g[2] - g[3])
    shaft = np.degrees(np.arccos(np.clip(abs(tool.shaft_dir @ axis), -1, 1)))
    return jaw, np.linalg.norm(k[2] - g[2]), shaft


def run(model: Path, frames: int, config: str | None = None) -> list[dict]:
    cfg = load_config(config)
    clip = render_clip(cfg, frames=max(frames, cfg.source.fake.clip_frames))  # --frames beyond the clip: a longer one
    rig = build_rig(cfg)
    images = [[cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in s] for s in clip.jpegs]
    frames = min(frames, len(images))
    # graspers the clip shows in two views or more (wrist visible), per frame set
    in_view = [int(((c.visibility[:, :, 2] == 2).sum(axis=0) >= 2).sum()) for c in clip.truths[:frames]]
    out = []
    for name, every, window, refine, inp, *more in MODES:
        det = Detector(model, window_hw=window, refine=refine, **({"input_hw": inp} if inp else {}),
                       head_model=cfg.resolve(cfg.detector.head_model) if cfg.detector.head_model else None)
        # a negative full_every: staggered full passes (guided.py)
        stage = (GuidedStage(det, rig, abs(every), staggered=every < 0, max_windows=more[0] if more else 0,
                             pose_every=more[1] if len(more) > 1 else 1, defer_full=len(more) > 2 and more[2],
                             confirm_sets=cfg.reconstruct.confirm_sets)     # as the tracker below
                 if abs(every) > 1 else ModelStage(det))
        rec, tracker = Reconstructor.from_config(rig, cfg), Tracker.from_config(cfg)  # the config's ports, smoothing
        err, ms, tools, observe_ms = {"jaw_mm": [], "wrist_mm": [], "shaft_deg": []}, [], [], []
        angles = []     # (measured, true) jaw opening, degrees
        phantoms = 0
        for i in range(frames):
            fs = SimpleNamespace(images=lambda i=i: images[i])
            t0 = time.perf_counter()
            dets = stage.detect_frameset(fs)
            ms.append((time.perf_counter() - t0) * 1e3)
            r = tracker.update(rec(dets, tracker.priors()), i / clip.fps)
            t0 = time.perf_counter()
            stage.observe(r)
            observe_ms.append((time.perf_counter() - t0) * 1e3)
            tools.append(len(r.tools))
            truth = clip.truths[i]
            phantoms += sum(not t.held and not (np.linalg.norm(truth.keypoints_3d[:, 2] - t.keypoints_mm[2], axis=1)
                                                <= PHANTOM_MM).any() for t in r.tools)
            for t in r.tools:
                for key, e in zip(err, _errors(t, truth.keypoints_3d)):
                    err[key].append(e)
                g = np.argmin([np.nanmean(np.linalg.norm(k - t.keypoints_mm, axis=1)) for k in truth.keypoints_3d])
                angles.append((t.jaw_angle_deg, truth.opening_deg[g]))
        passes = stage.counters()
        row = {"mode": name, "full_passes": passes.get("full", frames),
               "window_passes": passes.get("windows", 0),
               "views_read": 1 - passes.get("views_skipped", 0) / (frames * len(rig)), "tools_per_frame": float(np.mean(tools)),
               "tools_in_view_per_frame": float(np.mean(in_view)), "phantoms": int(phantoms),
               **{k: float(np.nanmedian(v)) if v else None for k, v in err.items()},
               "detect_median_ms": float(np.median(ms)), "detect_p90_ms": float(np.percentile(ms, 90)),
               "detect_mean_ms": float(np.mean(ms)), "observe_mean_ms": float(np.mean(observe_ms)),
               "jaw_angle_corr": _corr(angles)}
        print(f"{name:<34} full {row['full_passes']:3d} win {row['window_passes']:3d} tools {row['tools_per_frame']:.2f}"
              f" (in view {row['tools_in_view_per_frame']:.2f}) phantoms {phantoms} read {row['views_read']:.2f} | jaw {row['jaw_mm']:.2f} wrist {row['wrist_mm']:.2f} mm shaft {row['shaft_deg']:.2f} deg"
              f" jaw angle r {row['jaw_angle_corr']:.2f}"
              f" | detect {row['detect_median_ms']:.1f} / {row['detect_p90_ms']:.1f} ms (mean {row['detect_mean_ms']:.1f};"
              f" then observe {row['observe_mean_ms']:.1f})",
              flush=True)
        out.append(row)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(REPO / "models" / "easyvis-pose.onnx"))
    p.add_argument("--frames", type=int, default=90)
    p.add_argument("--out", default="")
    p.add_argument("--modes", default="", help="comma-separated mode names (default: all)")
    p.add_argument("--config", "-c", default=None, help="appliance config (default config/box-5cam.toml)")
    a = p.parse_args()
    if a.modes:
        want = [m.strip() for m in a.modes.split(",")]
        unknown = [m for m in want if m not in [x[0] for x in MODES]]
        if unknown:
            p.error(f"unknown mode(s) {unknown}; the modes are {[x[0] for x in MODES]}")
        MODES[:] = [m for m in MODES if m[0] in want]
    rows = run(Path(a.model), a.frames, a.config)
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
