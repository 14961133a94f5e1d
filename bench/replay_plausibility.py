"""A real recording through the pipeline twice, with the plausibility rules and without them.

    .venv/bin/python bench/replay_plausibility.py [--recording DIR] [--calibration TOML] [--model ONNX]

Defaults: the caliscope session in ../shared/data (a ChArUco board waved before four cameras, no
tool, no bean), its own calibration, the shipped model; in real time, as the daemon runs it.
"Before" emulates the rules of before by config: no working volume, bean_birth_views = 0,
confirm_sets = 1, and a replay that keeps the recorded times. Prints one JSON line per run.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.config import parse_config  # noqa: E402
from appliance.pipeline.loop import Pipeline  # noqa: E402
from drivers.replay import ReplaySource  # noqa: E402

CALISCOPE = REPO.parent / "shared" / "data" / "caliscope" / "post_optimization"


def run(cfg, before: bool) -> dict:
    src = None
    if before:
        cfg = cfg.model_copy(update={"reconstruct": cfg.reconstruct.model_copy(update={
            "bean_birth_views": 0, "confirm_sets": 1, "working_volume_mm": [(-1e9,) * 3, (1e9,) * 3]})})
        src = ReplaySource(cfg.resolve(cfg.source.replay.path), realtime=True, rebase=False)
    p = Pipeline(cfg, source=src, realtime=True)
    sets = []
    p.on_processed = lambda d: sets.append(d.rec)
    p.run(600)
    snap = p.status().model_dump()
    c = p.rig.centers.mean(axis=0)
    beans = [b for r in sets for b in r.beans]
    far = [float(np.linalg.norm(b.position_mm - c)) for b in beans]
    return {"run": "before" if before else "after", "frame_sets": len(sets),
            "poses_with_beans": sum(bool(r.beans) for r in sets), "beans": len(beans),
            "two_view_beans": sum(int(b.used.sum()) == 2 for b in beans),
            "tools": sum(len(r.tools) for r in sets),
            "farthest_bean_mm": round(max(far)) if far else None,
            "left_out_outside_volume": p.reconstruct.implausible,
            "latency_median_ms": snap["latency"]["median_ms"],
            "acquire_median_ms": (snap["stages"].get("acquire") or {}).get("median_ms")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(CALISCOPE / "calibration" / "extrinsic"))
    ap.add_argument("--calibration", default=str(CALISCOPE / "camera_array.toml"))
    ap.add_argument("--model", default=str(REPO / "models" / "easyvis-pose.onnx"))
    a = ap.parse_args()
    cfg = parse_config({"source": {"type": "replay", "replay": {"path": a.recording}},
                        "calibration": {"file": a.calibration}, "detector": {"model": a.model}})
    for before in (True, False):
        print(json.dumps(run(cfg, before)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
