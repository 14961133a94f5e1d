"""The done-when check of `appliance dataset mine` on the simulator, as a stand-in for a real box.

Renders the bean-drop clip in a box the shipped model never saw (sim/effects.py's UNSEEN_LOOK
and UNSEEN_EFFECTS; --look unseen-shaft with a bluish shaft too, default for the usual box), records it with `appliance record`'s own
code (the fake array as its source), mines the session as `appliance dataset mine` does, and
scores against the simulator's truth:

- the model alone: how many true grasper heads and beans it finds, per view;
- the flags: of the views flagged (all, and in the kept frame sets), how many the model got
  wrong (lab/mine_truth.py), by kind, and how many wrong views got a flag;
- the pre-labels placed by 3 or more views: px from the true keypoints (median, p90);
- that `appliance dataset import` reads the written pre-labels back.

    .venv/bin/python bench/mine_unseen.py --frames 300 --out runs/mine-unseen
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from drivers.fake import FakeTrocarArray, clip_frame  # noqa: E402

from appliance.config import load_config  # noqa: E402
from appliance.lab import mine as mining  # noqa: E402
from appliance.lab import prelabel  # noqa: E402
from appliance.lab.exchange import read_any  # noqa: E402
from appliance.lab.machine import machine  # noqa: E402
from appliance.lab.mine_truth import model_recall, score_flags, score_prelabels  # noqa: E402
from appliance.sim.clip import render_clip  # noqa: E402
from appliance.sim.effects import UNSEEN_EFFECTS, UNSEEN_LOOK, UNSEEN_SHAFT_LOOK  # noqa: E402
from appliance.tools.record import record  # noqa: E402


def recorded(cfg, config: Path, session: Path, frames: int, look=None, effects=None):
    """The clip of ``cfg`` in ``look`` and ``effects``, recorded into ``session`` by `appliance
    record`'s code with the fake array as its source; (clip, bounce, the recording's summary)."""
    clip = render_clip(cfg, frames=frames, look=look, effects=effects, progress=print)
    f = cfg.source.fake
    bounce = f.replay == "bounce"
    source = FakeTrocarArray(clip.cameras, clip.jpegs, fps=f.fps, synced=f.synced, seed=f.seed,
                             size=(cfg.sim.width, cfg.sim.height), bounce=bounce)
    return clip, bounce, record(cfg, config, session, frames=frames, overwrite=True, source=source)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "config" / "box-5cam.toml"))
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--look", choices=["unseen", "unseen-shaft", "default"], default="unseen")
    ap.add_argument("--keep", type=int, default=20)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = Path(args.config)
    cfg = load_config(config)
    cfg = cfg.model_copy(update={"source": cfg.source.model_copy(update={
        "fake": cfg.source.fake.model_copy(update={"clip_frames": args.frames})})})
    look, fx = {"unseen": (UNSEEN_LOOK, UNSEEN_EFFECTS), "unseen-shaft": (UNSEEN_SHAFT_LOOK, UNSEEN_EFFECTS),
                "default": (None, None)}[args.look]
    t0 = time.monotonic()
    session = out / "session"
    clip, bounce, rec = recorded(cfg, config, session, args.frames, look, fx)
    print(f"recorded {rec.frame_sets} frame sets in {time.monotonic() - t0:.0f} s")

    t1 = time.monotonic()
    settings = mining.MineSettings(keep=args.keep)
    # the config it was recorded with (the session's replay.toml gives the same rig and models)
    miner = mining.mine(load_config(config), session, settings, progress=print)
    mine_s = time.monotonic() - t1
    truths = [clip.truths[clip_frame(m.sync_index, len(clip.truths), bounce)] for m in miner.sets]
    chosen = miner.pick()
    frames = prelabel.read_images(miner, session, {(m.index, v) for m in chosen for v in m.views()})
    written = prelabel.write(out / "mined", session, miner, chosen, frames)
    back = read_any("coco", out / "mined" / "annotations.json")
    back_cvat = read_any("cvat", out / "mined" / "annotations.xml")

    report = {
        "command": " ".join(["bench/mine_unseen.py", *sys.argv[1:]]),
        "commit": subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                                 capture_output=True, text=True).stdout.strip(),
        "machine": machine(), "look": args.look, "frame_sets": len(miner.sets), "mine_seconds": round(mine_s, 1),
        "model": model_recall(miner, truths),
        "flags": miner.counts(), "truth": score_flags(miner, truths, chosen),
        "prelabels": score_prelabels(miner, truths, chosen),
        "prelabels_every_flagged_view": score_prelabels(miner, truths, [m for m in miner.sets if m.flags]),
        "written": written, "import_reads_back": {"coco": len(back), "cvat": len(back_cvat)},
    }
    (out / "summary.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
