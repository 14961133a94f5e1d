"""The paper's Table II (models M1-M4, trained with no, marker, background or both
substitutions, evaluated on S1-S4) and its pruning tables (M4 trained on a share of the data,
evaluated on S3 and S4), with our simulator, our models and a fixed CPU budget per training;
our figures beside the paper's, and a plot of pose precision against the data fraction.

Every training is time-boxed (``minutes``), so the whole set fits a few CPU hours: the
figures say what that budget buys, not what the paper's GPU epochs did. P and R are taken at
the best-F1 confidence and the OKS constant is Ultralytics' (k 0.364), as the paper reports.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from appliance.errors import ApplianceError

# The paper's pose-estimation (PE) rows, (P, R, mAP50, mAP50:95).
PAPER_TABLE2 = {
    "M1": {"S1": (0.993, 0.993, 0.995, 0.994), "S2": (0.991, 0.994, 0.995, 0.994),
           "S3": (0.580, 0.347, 0.343, 0.328), "S4": (0.592, 0.325, 0.326, 0.313)},
    "M2": {"S1": (0.998, 0.994, 0.995, 0.995), "S2": (0.997, 0.993, 0.995, 0.995),
           "S3": (0.653, 0.293, 0.312, 0.305), "S4": (0.716, 0.309, 0.339, 0.332)},
    "M3": {"S1": (0.989, 0.987, 0.988, 0.910), "S2": (0.989, 0.988, 0.986, 0.903),
           "S3": (0.936, 0.970, 0.976, 0.901), "S4": (0.935, 0.969, 0.975, 0.902)},
    "M4": {"S1": (0.994, 0.996, 0.995, 0.995), "S2": (0.994, 0.996, 0.995, 0.995),
           "S3": (0.955, 0.960, 0.986, 0.985), "S4": (0.966, 0.959, 0.987, 0.987)},
}
PAPER_FRACTIONS = (0.02, 0.04, 0.06, 0.08, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0)
PAPER_PRUNED_PE_P = {
    "S3": (0.882, 0.926, 0.970, 0.978, 0.972, 0.989, 0.984, 0.993, 0.994, 0.985, 0.995, 0.988, 0.989, 0.995),
    "S4": (0.890, 0.927, 0.970, 0.979, 0.970, 0.986, 0.983, 0.991, 0.985, 0.983, 0.985, 0.991, 0.985, 0.992),
}
MODELS = {"M1": "none", "M2": "marker", "M3": "background", "M4": "both"}
VARIANTS = ("S1", "S2", "S3", "S4")
PAPER_K = 0.364          # Ultralytics' val OKS (sigma 1/K, area 0.53 WH) in eq. 7


@dataclass(frozen=True)
class Plan:
    """What to train: ``images`` synthetic training images a dataset, ``minutes`` a model."""
    out: Path
    minutes: float = 10.0
    images: int = 3000
    val_images: int = 300
    seed: int = 0
    init: str = "pretrained"
    scale: str = "t"
    models: tuple[str, ...] = tuple(MODELS)
    fractions: tuple[float, ...] = (0.02, 0.04, 0.06, 0.10, 0.20, 0.40, 1.0)


def _pose(r: dict) -> tuple[float, float, float, float]:
    """(P, R, mAP50, mAP50:95) of evaluate()'s pose scores, P and R at the best-F1 confidence."""
    best = r.get("pose_best_f1") or r["pose"]
    return (best["precision"], best["recall"], r["pose"]["map50"], r["pose"]["map50_95"])


def run(plan: Plan, progress=print) -> dict:
    """Make the four datasets, train and evaluate every model of ``plan``; the results (also
    written to ``plan.out / "tables.json"`` after each model, so a stopped run keeps its part)."""
    from appliance.detect.model import Detector
    from appliance.lab.dataset import AUGMENTS, synth
    from appliance.lab.evaluate import evaluate
    from appliance.lab.pretrained import resolve_init

    out = Path(plan.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "tables.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    results.setdefault("plan", {k: (str(v) if isinstance(v, Path) else v) for k, v in plan.__dict__.items()})
    jobs = [(m, MODELS[m], 1.0, VARIANTS) for m in plan.models]
    jobs += [(f"M4@{f:g}", "both", f, ("S3", "S4")) for f in plan.fractions if f < 1.0]
    init = resolve_init(plan.init) if plan.init else None
    for name, augment, fraction, variants in jobs:
        if name in results.get("models", {}):
            continue
        data = out / f"data-{augment}"
        if not (data / "data.yaml").exists():
            synth(data, plan.images, seed=plan.seed, val_images=plan.val_images, augment_p=AUGMENTS[augment])
        run_dir = out / f"train-{name.replace('@', '-')}"
        t0 = time.monotonic()
        onnx = run_dir / "model.onnx"
        # training in its own process: torch beside this one's EGL context (synthesis) crashes
        cmd = [str(Path(sys.executable).parent / "appliance"), "train", "--data", str(data), "--run", str(run_dir),
               "--hours", f"{plan.minutes / 60:.6f}", "--scale", plan.scale, "--seed", str(plan.seed),
               "--fraction", f"{fraction:g}", "--export", str(onnx)] + (["--init", str(init)] if init else [])
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            raise ApplianceError(f"training {name} failed ({' '.join(cmd)}):\n{done.stderr[-2000:]}")
        (run_dir / "train.log").write_text(done.stdout + done.stderr)
        seconds = time.monotonic() - t0
        det = Detector(onnx, conf_threshold=0.001, refine=False, head_model=None)
        sigmas = np.full((2, 4), PAPER_K)
        r = evaluate(det, data, list(variants), sigmas=sigmas, conf_threshold=0.35)   # S1-S4 alike in each
        results.setdefault("models", {})[name] = {
            "augment": augment, "fraction": fraction, "train_seconds": round(seconds),
            "train_images": int(round(plan.images * fraction)),
            "pose": {v: _pose(r["variants"][v]) for v in variants}}
        path.write_text(json.dumps(results, indent=1))
        progress(f"{name}: {results['models'][name]['pose']}")
    return results


def markdown(results: dict) -> str:
    """Table II and the pruning table, ours beside the paper's (PE rows)."""
    models = results.get("models", {})
    lines = ["| model | val | ours P / R / mAP50 / mAP50:95 | paper P / R / mAP50 / mAP50:95 |", "|---|---|---|---|"]
    for m in MODELS:
        for v in VARIANTS:
            if m in models and v in models[m]["pose"]:
                ours = " / ".join(f"{x:.3f}" for x in models[m]["pose"][v])
                lines.append(f"| {m} | {v} | {ours} | {' / '.join(f'{x:.3f}' for x in PAPER_TABLE2[m][v])} |")
    lines += ["", "| data | train images | S3 ours P / R / mAP50:95 | S3 paper P | S4 ours P / R / mAP50:95 | S4 paper P |",
              "|---|---|---|---|---|---|"]
    pruned = sorted((m for m in models.values() if m["augment"] == "both"), key=lambda m: m["fraction"])
    for m in pruned:
        f, cells = m["fraction"], []
        for v in ("S3", "S4"):
            p = m["pose"][v]
            paper = dict(zip(PAPER_FRACTIONS, PAPER_PRUNED_PE_P[v])).get(round(f, 2))
            cells += [f"{p[0]:.3f} / {p[1]:.3f} / {p[3]:.3f}", f"{paper:.3f}" if paper else "—"]
        lines.append(f"| {f:.0%} | {m['train_images']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(results: dict, path: Path) -> Path:
    """Pose precision against the data fraction, S3 and S4, ours and the paper's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = results.get("models", {})
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for v, colour in (("S3", "tab:blue"), ("S4", "tab:orange")):
        ax.plot(PAPER_FRACTIONS, PAPER_PRUNED_PE_P[v], "--", color=colour, label=f"paper, {v}")
        ours = sorted((m["fraction"], m["pose"][v][0]) for m in models.values()
                      if m["augment"] == "both" and v in m["pose"])
        if ours:
            ax.plot(*zip(*ours), "o-", color=colour, label=f"ours, {v}")
    ax.set_xscale("log")
    ax.set_xlabel("share of the training data")
    ax.set_ylabel("pose precision (k 0.364)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
