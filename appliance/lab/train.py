"""Train the YOLOv8-Pose model offline with Ultralytics (the ``[train]`` extra), export ONNX.

Everything stays inside the run folder: Ultralytics' settings dir, a local font
(its dataset check would download Arial otherwise), matplotlib's cache. No
hub weights: the model is built from a YAML with our own scale and
trained from scratch on the synthetic dataset, or fine-tuned from the COCO-pretrained
checkpoint of ``pretrained.py``. ``resume`` continues from the
run's ``last.pt``.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

from appliance.errors import ApplianceError

# [depth, width, max_channels]; "t" is ours (about 0.9 M parameters), "n" is stock.
SCALES = {"t": [0.33, 0.125, 1024], "n": [0.33, 0.25, 1024]}
# YOLO11-pose at our "t" width: what the COCO-pretrained n is sliced down to (sliced_checkpoint).
SCALES_11 = {"t": [0.50, 0.125, 1024]}


def _offline_env(run: Path) -> None:
    cfg = run / "ultralytics-config"
    (cfg / "Ultralytics").mkdir(parents=True, exist_ok=True)
    for font in (cfg / "Ultralytics" / "Arial.ttf", cfg / "Arial.ttf"):
        if not font.exists():
            import importlib.util

            mpl = Path(importlib.util.find_spec("matplotlib").origin).parent
            shutil.copy(mpl / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf", font)
    os.environ.update(YOLO_OFFLINE="1", YOLO_CONFIG_DIR=str(cfg), MPLCONFIGDIR=str(run / "mpl"),
                      YOLO_VERBOSE="True")


def widen_keypoint_head(channels: int) -> None:
    """Make every Pose head built from now on (in this process) have ``channels`` in its keypoint
    branch. Ultralytics sizes it max(P3 channels / 4, 3K): 12 at our scale, for 4 keypoints,
    against 64 for the boxes; weights that fit load into it, the rest starts fresh. The exported
    graph carries the width, so the runtime needs nothing."""
    import torch.nn as nn
    from ultralytics.nn.modules import head
    from ultralytics.nn.modules.conv import Conv

    stock = getattr(head.Pose, "_easyvis_stock_init", head.Pose.__init__)

    def init(self, *args, **kwargs):
        stock(self, *args, **kwargs)
        ch = [seq[0].conv.in_channels for seq in self.cv4]
        self.cv4 = nn.ModuleList(nn.Sequential(Conv(x, channels, 3), Conv(channels, channels, 3),
                                               nn.Conv2d(channels, self.nk, 1)) for x in ch)

    head.Pose._easyvis_stock_init = stock
    head.Pose.__init__ = init


def widen_checkpoint(src: Path, dst: Path, channels: int) -> Path:
    """Weights ``src`` with their keypoint branch widened to ``channels``, function-preserving
    (Net2Net): the old channels keep their weights, the new ones start random but reach the
    output through zero weights, so the widened model predicts exactly what ``src`` did and
    training adds capacity instead of relearning the keypoints from scratch."""
    import torch
    from ultralytics.nn.tasks import PoseModel

    ck = torch.load(str(src), map_location="cpu", weights_only=False)
    old = (ck.get("ema") or ck["model"]).float()
    widen_keypoint_head(channels)
    new = PoseModel(old.yaml, nc=old.model[-1].nc, data_kpt_shape=old.model[-1].kpt_shape, verbose=False)
    new.load(old)                                          # everything but the keypoint branch
    new.names = old.names
    with torch.no_grad():
        for a, b in zip(old.model[-1].cv4, new.model[-1].cv4):
            c = a[0].conv.out_channels
            for k in (0, 1):
                b[k].conv.weight[:c, :a[k].conv.in_channels] = a[k].conv.weight
                if k == 1:
                    b[k].conv.weight[:c, c:] = 0           # old channels do not see new ones
                for name in ("weight", "bias", "running_mean", "running_var"):
                    getattr(b[k].bn, name)[:c] = getattr(a[k].bn, name)
            b[2].weight.zero_()
            b[2].weight[:, :c] = a[2].weight
            b[2].bias.copy_(a[2].bias)
    torch.save({"model": new, "train_args": ck.get("train_args", {}), "epoch": -1,
                "date": ck.get("date"), "version": ck.get("version")}, str(dst))
    return Path(dst)


def model_yaml(run: Path, scale: str, family: str = "v8") -> Path:
    """Write yolov8-pose (or, ``family`` "11", yolo11-pose) with only our scale (the name must
    not let Ultralytics guess one)."""
    import ultralytics

    name = {"v8": "yolov8-pose.yaml", "11": "yolo11-pose.yaml"}[family]
    src = Path(ultralytics.__file__).parent / "cfg" / "models" / family / name
    scales = SCALES if family == "v8" else SCALES_11
    lines, out, skip = src.read_text().splitlines(), [], False
    for line in lines:
        if line.startswith("scales:"):
            out += ["scales:", f"  {scale}: {scales[scale]}"]
            skip = True
            continue
        if skip and line.startswith("  "):
            continue
        skip = False
        out.append(line)
    path = run / f"easyvis-pose-{family}{scale}.yaml"
    path.write_text("\n".join(out) + "\n")
    return path


def sliced_checkpoint(src: Path, run: Path, scale: str, kpt_shape=(4, 3), nc: int = 2) -> Path:
    """A YOLO11-pose of our smaller ``scale`` initialised from the larger pretrained ``src`` by
    weight selection: every tensor takes the leading slice of the same tensor of ``src`` (the
    first channels, the first attention heads), so the small model starts with COCO's features
    where a random start has none. Tensors with no counterpart (the class and keypoint outputs)
    stay as built."""
    import torch
    from ultralytics.nn.tasks import PoseModel

    ck = torch.load(str(src), map_location="cpu", weights_only=False)
    big = (ck.get("ema") or ck["model"]).float().state_dict()
    model = PoseModel(str(model_yaml(run, scale, "11")), nc=nc, data_kpt_shape=list(kpt_shape), verbose=False)
    state, taken = model.state_dict(), 0
    with torch.no_grad():
        for name, t in state.items():
            b = big.get(name)
            if b is None or b.ndim != t.ndim or any(x > y for x, y in zip(t.shape, b.shape)):
                continue
            t.copy_(b[tuple(slice(0, n) for n in t.shape)] if t.ndim else b)
            taken += 1
    model.names = {0: "grasper", 1: "bean"}
    out = run / f"init-sliced-{scale}.pt"
    torch.save({"model": model, "train_args": {"task": "pose"}, "epoch": -1, "date": ck.get("date"),
                "version": ck.get("version"), "sliced": {"from": str(src), "tensors": taken, "of": len(state)}},
               str(out))
    print(f"sliced {taken} of {len(state)} tensors from {src}", flush=True)
    return out


def train(data: Path, run: Path, hours: float = 1.5, epochs: int = 100, imgsz: int = 320,
          batch: int = 16, scale: str = "t", workers: int = 2, seed: int = 0,
          init: Path | None = None, lr0: float | None = None, kpt_channels: int = 0,
          fraction: float = 1.0) -> Path:
    """Train (or resume) and return the best checkpoint. ``init``: start from these
    weights (a fine-tuning stage, or COCO-pretrained ones whose head Ultralytics re-makes for
    our classes and keypoints) instead of the model YAML. ``kpt_channels``: a keypoint branch
    this wide (widen_keypoint_head), 0 for Ultralytics' own. ``fraction``: train on the first
    share of the (shuffled at synthesis) training images."""
    data, run = Path(data).resolve(), Path(run).resolve()
    run.mkdir(parents=True, exist_ok=True)
    _offline_env(run)  # before the import: Ultralytics reads its settings dir at import
    try:
        from ultralytics import YOLO
    except ImportError:
        raise ApplianceError("appliance train needs the training extra: run "
                             "`deploy/bootstrap.sh --train` (it makes .venv-train) and use "
                             ".venv-train/bin/appliance train") from None
    if not 0 < fraction <= 1:
        raise ApplianceError(f"--fraction {fraction}: give a share of the training images in (0, 1]")
    if not (data / "data.yaml").exists():
        raise ApplianceError(f"{data}: no data.yaml; make the dataset with "
                             f"`appliance dataset synth --out {data}`")
    if kpt_channels:
        widen_keypoint_head(kpt_channels)
        if init and not (run / "train" / "weights" / "last.pt").exists():
            init = widen_checkpoint(Path(init), run / f"init-kpt{kpt_channels}.pt", kpt_channels)
    last = run / "train" / "weights" / "last.pt"
    t0 = time.time()
    if last.exists():
        model = YOLO(str(last))
        model.train(resume=True)
    else:
        coco = bool(init) and finetune_from_coco(Path(init))
        if coco and scale != "n":
            init = sliced_checkpoint(Path(init), run, scale)
        model = YOLO(str(init), task="pose") if init else YOLO(str(model_yaml(run, scale)), task="pose")
        # Ultralytics' optimizer "auto" ignores lr0 (it picks MuSGD at 0.01 for runs this
        # long), so a given lr0 names that same optimizer explicitly for it to take effect.
        extra = {} if lr0 is None else {"lr0": lr0, "optimizer": "MuSGD", "warmup_epochs": 0}
        if coco:
            # A COCO start fine-tunes: "auto" would pick MuSGD at 0.01 for a 100-epoch
            # nominal run and warm up for 3 epochs, more than a CPU budget of a few epochs holds.
            extra = {"optimizer": "AdamW", "lr0": lr0 or 0.002, "warmup_epochs": 0.2}
        model.train(data=str(data / "data.yaml"), epochs=epochs, time=hours or None, imgsz=imgsz,
                    batch=batch, workers=workers, device="cpu", project=str(run), name="train",
                    exist_ok=True, plots=False, amp=False, seed=seed, deterministic=False,
                    cache="ram", patience=1000, verbose=True, fraction=fraction, **extra)
    best = run / "train" / "weights" / "best.pt"
    (run / "train_time.json").write_text(json.dumps({"seconds": time.time() - t0}))
    return best


def finetune_from_coco(init: Path) -> bool:
    """Whether ``init`` is one of the pinned COCO-pretrained checkpoints (by content)."""
    from appliance.lab.pretrained import NAMES

    return Path(init).stat().st_size in {c.size for c in NAMES.values()} and \
        sha256(Path(init)) in {c.sha256 for c in NAMES.values()}


def _dfl_softmax_on_bins(self, x):
    """Ultralytics' DFL, the same numbers with the softmax over the bins axis as laid out:
    (B, 4*c1, A) -> (B, 4, A). The stock graph transposes to put the bins on axis 1 first,
    and ONNX Runtime's softmax on a middle axis of that layout is slow on CPU: this export
    runs 11% faster per 5-view batch (bench detector), outputs equal to 1e-5."""
    b, _, a = x.shape
    p = x.view(b, 4, self.c1, a).softmax(2)
    return (p * self.conv.weight.view(1, 1, self.c1, 1)).sum(2)


def export(weights: Path, out: Path, imgsz: tuple[int, int] = (256, 320)) -> Path:
    """Export to ONNX with dynamic batch (5 or 10 views per call) and copy to ``out``."""
    from ultralytics import YOLO
    from ultralytics.nn.modules import block

    _offline_env(Path(weights).resolve().parents[2])
    model = YOLO(str(weights))
    stock = block.DFL.forward
    block.DFL.forward = _dfl_softmax_on_bins
    try:
        path = Path(model.export(format="onnx", imgsz=list(imgsz), dynamic=True, simplify=True,
                                 opset=17, device="cpu"))
    finally:
        block.DFL.forward = stock
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, out)
    return out


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
