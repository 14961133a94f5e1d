"""One round of the paper's dataset loop on the simulator, as a stand-in for a real box:
mine a recording of a box the model never saw, accept the pre-labels as they are, fine-tune on
them mixed with the synthetic set, and measure the model alone on a held-out recording of the
same box (other motion) before and after.

1. render the bean-drop clip in the unseen box (sim/effects.py's UNSEEN_LOOK and UNSEEN_EFFECTS)
   with the task's motion seed ``--seed``, record it with `appliance record`'s code, mine it with
   the start model (`appliance dataset mine --keep K`), write the pre-labels (COCO);
2. accept: `appliance dataset import --format coco` of those files, with ``--copies`` substituted
   copies of each image;
3. fine-tune: `appliance train --init START --data synthetic+mined --ratio`, for ``--minutes``,
   export ONNX;
4. the held-out recording (motion seed ``--seed + 1``): grasper heads and beans the model finds
   per view (lab/mine_truth.py's ``model_recall``), the start model and the fine-tuned one.

    .venv-train/bin/python bench/finetune_round.py --start runs/train-pn/train/weights/best.pt \
        --start-onnx runs/train-pn/pose.onnx --out runs/round1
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

from drivers.fake import clip_frame  # noqa: E402

from appliance.config import load_config  # noqa: E402
from appliance.lab import mine as mining  # noqa: E402
from appliance.lab import prelabel  # noqa: E402
from appliance.lab.exchange import import_dataset  # noqa: E402
from appliance.lab.machine import machine  # noqa: E402
from appliance.lab.mine_truth import model_recall, score_prelabels  # noqa: E402
from appliance.lab.mix import mix  # noqa: E402
from appliance.sim.effects import UNSEEN_EFFECTS, UNSEEN_LOOK  # noqa: E402
from mine_unseen import recorded  # noqa: E402  (bench/: the unseen clip, recorded)


def _config(path: Path, frames: int, seed: int, model: Path):
    cfg = load_config(path)
    return cfg.model_copy(update={
        "source": cfg.source.model_copy(update={"fake": cfg.source.fake.model_copy(update={"clip_frames": frames})}),
        "sim": cfg.sim.model_copy(update={"seed": seed}),
        "detector": cfg.detector.model_copy(update={"model": str(Path(model).resolve())})})


def measured(cfg, session: Path, clip, bounce: bool, keep: int):
    miner = mining.mine(cfg, session, mining.MineSettings(keep=keep), progress=None)
    truths = [clip.truths[clip_frame(m.sync_index, len(clip.truths), bounce)] for m in miner.sets]
    return miner, truths


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "config" / "box-10cam.toml"))
    ap.add_argument("--start", required=True, help="the start model's checkpoint (.pt)")
    ap.add_argument("--start-onnx", required=True, help="the same model exported (what mining runs)")
    ap.add_argument("--synthetic", default=str(REPO / "runs" / "dataset-h2"))
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--eval-frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0, help="the mined recording's motion seed (held-out: +1)")
    ap.add_argument("--keep", type=int, default=60)
    ap.add_argument("--copies", type=int, default=2, help="substituted copies of each accepted image")
    ap.add_argument("--ratio", default="3:1", help="synthetic:mined share of each epoch")
    ap.add_argument("--images", type=int, default=2400, help="training images an epoch")
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--lr0", type=float, default=0.001)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    config = Path(args.config)
    from appliance.lab.train import sha256

    t0 = time.monotonic()
    cfg = _config(config, args.frames, args.seed, Path(args.start_onnx))
    clip, bounce, _ = recorded(cfg, config, out / "session", args.frames, UNSEEN_LOOK, UNSEEN_EFFECTS)
    miner, truths = measured(cfg, out / "session", clip, bounce, args.keep)
    chosen = miner.pick()
    frames = prelabel.read_images(miner, out / "session", {(m.index, v) for m in chosen for v in m.views()})
    written = prelabel.write(out / "mined", out / "session", miner, chosen, frames)
    pre = score_prelabels(miner, truths, chosen)
    accepted = import_dataset("coco", out / "mined" / "annotations.json", out / "real", copies=args.copies,
                              overwrite=True)
    mined_s = time.monotonic() - t0
    print(f"mined and accepted: {written} {accepted} in {mined_s:.0f} s", flush=True)

    a, b = (float(x) for x in args.ratio.split(":"))
    data = mix([(Path(args.synthetic), a), (out / "real", b)], out / "data", images=args.images)
    run = out / "train"
    # its own process: torch beside this one's EGL context and ONNX Runtime session crashes
    subprocess.run([str(Path(sys.executable).parent / "appliance"), "train", "--data", str(data), "--run", str(run),
                    "--hours", str(args.minutes / 60), "--init", str(Path(args.start).resolve()),
                    "--lr0", str(args.lr0)], check=True)
    after = out / "after.onnx"
    subprocess.run([sys.executable, "-c", "import sys; from pathlib import Path; from appliance.lab.train import export; "
                    "export(Path(sys.argv[1]), Path(sys.argv[2]))", str(run / "train" / "weights" / "last.pt"),
                    str(after)], check=True)
    train_s = json.loads((run / "train_time.json").read_text())["seconds"]

    ecfg = _config(config, args.eval_frames, args.seed + 1, Path(args.start_onnx))
    eclip, ebounce, _ = recorded(ecfg, config, out / "heldout", args.eval_frames, UNSEEN_LOOK, UNSEEN_EFFECTS)
    results = {}
    for name, model in (("before", Path(args.start_onnx)), ("after", after)):
        m, t = measured(_config(config, args.eval_frames, args.seed + 1, model), out / "heldout", eclip, ebounce, 1)
        results[name] = {"model": str(model), "sha256": sha256(model), **model_recall(m, t)}
    report = {
        "command": " ".join(["bench/finetune_round.py", *sys.argv[1:]]),
        "commit": subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                                 capture_output=True, text=True).stdout.strip(),
        "machine": machine(), "mined": {"frame_sets": len(miner.sets), "kept": len(chosen), "written": written,
                                        "accepted": accepted, "prelabels_3_views": pre, "seconds": round(mined_s)},
        "train_seconds": round(train_s), "heldout_frame_sets": args.eval_frames, **results,
    }
    (out / "round.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
