"""Model scale t (width 0.125, ours) against Ultralytics' n, trained from scratch for the same
wall-clock budget on the same subset of a dataset, one after the other (never both at once:
the machine has 2 cores). Prints Ultralytics' own S4 validation per epoch side by side, and
each scale's score at the other's last epoch time. Needs the [train] extra.

    .venv-train/bin/python bench/compare_scales.py --data runs/dataset-h2 --images 1200 --hours 0.67 --out runs/scale-cmp

Then score the exports with `appliance eval detector --model OUT/easyvis-pose-{t,n}.onnx` and
time them with `appliance bench detector --model ...` (models/README.md has the numbers).
"""
from __future__ import annotations

import argparse
import csv
import random
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.lab.train import train, export  # noqa: E402

COLUMNS = {"time": "time", "box": "metrics/mAP50-95(B)", "pose": "metrics/mAP50-95(P)"}


def subset(data: Path, images: int, out: Path, seed: int) -> Path:
    """A data.yaml over ``images`` training images drawn at random (all kinds in their share),
    validating on the dataset's own val split."""
    src = (data / "data.yaml").read_text().splitlines()
    files = sorted((data / "images" / "train").glob("*.jpg"))
    if len(files) < images:
        raise SystemExit(f"{data}/images/train: {len(files)} images, fewer than --images {images}")
    random.Random(seed).shuffle(files)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train.txt").write_text("".join(f"{p.resolve()}\n" for p in sorted(files[:images])))
    lines = [f'path: "{data.resolve()}"' if ln.startswith("path:") else
             f'train: "{(out / "train.txt").resolve()}"' if ln.startswith("train:") else ln for ln in src]
    (out / "data.yaml").write_text("\n".join(lines) + "\n")
    return out


def history(run: Path) -> list[dict[str, float]]:
    with open(run / "train" / "results.csv") as f:
        return [{k: float(row[c].strip()) for k, c in COLUMNS.items()}
                for row in ({k.strip(): v for k, v in r.items()} for r in csv.DictReader(f))]


def at(hist: list[dict[str, float]], seconds: float) -> dict[str, float]:
    """The last epoch that ended by ``seconds``."""
    done = [h for h in hist if h["time"] <= seconds]
    return done[-1] if done else {"time": 0.0, "box": 0.0, "pose": 0.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "dataset-h2")
    ap.add_argument("--images", type=int, default=1200)
    ap.add_argument("--hours", type=float, default=0.67, help="wall-clock budget per scale")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "scale-cmp")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    data = subset(args.data, args.images, args.out / "data", args.seed)
    hist = {}
    for scale in ("t", "n"):
        best = train(data, args.out / scale, hours=args.hours, scale=scale, seed=args.seed)
        export(best, args.out / f"easyvis-pose-{scale}.onnx")
        hist[scale] = history(args.out / scale)
    print(f"{'epoch':>5} | {'t s':>6} {'t box':>6} {'t pose':>6} | {'n s':>6} {'n box':>6} {'n pose':>6}")
    for e in range(max(len(h) for h in hist.values())):
        cells = [f"{h[e]['time']:6.0f} {h[e]['box']:6.3f} {h[e]['pose']:6.3f}" if e < len(h) else " " * 20
                 for h in (hist["t"], hist["n"])]
        print(f"{e + 1:>5} | {cells[0]} | {cells[1]}")
    for a, b in (("t", "n"), ("n", "t")):
        end = hist[b][-1]["time"]
        h = at(hist[a], end)
        print(f"at {end:.0f} s ({b}'s last epoch): {a} box {h['box']:.3f} pose {h['pose']:.3f}, "
              f"{b} box {hist[b][-1]['box']:.3f} pose {hist[b][-1]['pose']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
