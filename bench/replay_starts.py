"""Short replays of the daemon's stages from many starts: does a tracking state go wrong and stay
wrong? Deterministic, without the real-time loop (issue 20).

    .venv/bin/python bench/replay_starts.py [-c config/box-5cam.toml] [--replays 100] [--seed 11]

Each replay feeds the fake array's clip, as the fake array replays it (bouncing, drivers/fake.py
clip_frame), frame set by frame set through the config's detect stage (build_detector), the
Reconstructor and the Tracker, as the loop does (detect, reconstruct with the tracker's priors,
track, observe). Drawn per replay: the start frame set; a share of frame sets dropped (0, 20, 40
or 60 %; a drop skips 1-3), as the real loop drops those it cannot take; the order of the views
(half the replays; the staggered whole frames then fall on other views); the stagger's phase. The
published poses are scored against the clip's truth (lab/eval_reconstruction.py score_poses) from
the ``--skip``-th frame set on; a frame set is wrong where a pose's jaws are over 5 mm or its
shaft over 5 deg off.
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

from drivers.fake import clip_frame  # noqa: E402

from appliance.config import load_config  # noqa: E402
from appliance.lab.eval_reconstruction import pose_errors, pose_medians, score_poses  # noqa: E402
from appliance.pipeline.build import build_detector, build_rig  # noqa: E402
from appliance.reconstruct.reconstructor import Reconstructor  # noqa: E402
from appliance.reconstruct.track import Tracker  # noqa: E402
from appliance.sim.clip import render_clip  # noqa: E402

WRONG_JAW_MM, WRONG_SHAFT_DEG = 5.0, 5.0


def replay(cfg, clip, images, rig, start: int, frames: int, drop: float, order: list[int], phase: int,
           seed: int) -> list[dict]:
    """Per frame set the errors of its published (not held) poses, as score_poses gives them."""
    rng = np.random.default_rng(seed)
    sub = rig.subset([rig.names[v] for v in order])
    stage = build_detector(cfg, clip, sub)
    stage._k = phase                  # the stagger's phase (guided.py: view v's whole frame at k + v)
    rec, tracker = Reconstructor.from_config(sub, cfg), Tracker.from_config(cfg)
    out, seq = [], start
    for i in range(frames):
        if i and drop and rng.random() < drop:
            seq += 1 + int(rng.integers(0, 3))
        f = clip_frame(seq, len(images), bounce=True)
        ims = [images[f][v] for v in order]
        fs = SimpleNamespace(images=lambda ims=ims: ims)
        stage.read(fs)
        r = tracker.update(rec(stage.detect_frameset(fs), tracker.priors()), seq / clip.fps)
        stage.observe(r)
        err = pose_errors()
        score_poses(r, clip.truths[f], err)
        out.append(err)
        seq += 1
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", "-c", default=str(REPO / "config" / "box-5cam.toml"))
    p.add_argument("--replays", type=int, default=100)
    p.add_argument("--frames", type=int, default=90, help="frame sets a replay")
    p.add_argument("--skip", type=int, default=30, help="frame sets not scored at the start (finding the tool)")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--out", default="", help="JSON lines, one a replay")
    a = p.parse_args()
    cfg = load_config(a.config)
    clip = render_clip(cfg)
    rig = build_rig(cfg)
    images = [[cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in s] for s in clip.jpegs]
    period = 2 * len(images) - 2
    rng = np.random.default_rng(a.seed)
    rows, t0 = [], time.perf_counter()
    for n in range(a.replays):
        draw = {"start": int(rng.integers(0, period)), "drop": float(rng.choice([0.0, 0.2, 0.4, 0.6])),
                "order": [int(v) for v in rng.permutation(len(rig))] if rng.random() < 0.5 else list(range(len(rig))),
                "phase": int(rng.integers(0, 8)), "seed": int(rng.integers(0, 1000))}
        errs = replay(cfg, clip, images, rig, frames=a.frames, **draw)[a.skip:]
        wrong = sum(any(j > WRONG_JAW_MM for j in e["jaw"]) or any(s > WRONG_SHAFT_DEG for s in e["shaft_deg"])
                    for e in errs)
        total = pose_errors()
        for e in errs:
            for k in total:
                total[k] += e[k]
        row = {**draw, **pose_medians(total), "wrong_frame_sets": int(wrong)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if a.out:
        Path(a.out).write_text("".join(json.dumps(r) + "\n" for r in rows))
    worst = max(rows, key=lambda r: r["wrong_frame_sets"])
    print(f"{len(rows)} replays of {a.frames} frame sets ({time.perf_counter() - t0:.0f} s): "
          f"{sum(r['wrong_frame_sets'] for r in rows)} wrong of {sum(r['tool_poses'] for r in rows)} scored poses' "
          f"frame sets, {sum(r['wrong_frame_sets'] > 10 for r in rows)} replays with over 10; the worst "
          f"{worst['wrong_frame_sets']} (start {worst['start']}, drop {worst['drop']}, order {worst['order']}, "
          f"phase {worst['phase']}); replay medians at worst: jaws "
          f"{max(r['jaw_median'] or 0 for r in rows):.2f} mm, shaft {max(r['shaft_deg_median'] or 0 for r in rows):.2f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
