"""Train the grasper head model (appliance/head.py) on the synthetic dataset; export ONNX.

The ``[train]`` extra's torch, CPU only. Samples are the dataset's grasper labels, each cut
``jitter`` times around its labelled wrist with the detector's kind of error (wrist a few
px off, shaft direction some degrees off, the head's size misjudged), so the model learns to
correct the pose model's keypoints, not to repeat the label it was centred on. Crops are cut
as ``head.SCALED`` says (the head's size normalised), and that geometry is written into the
exported model's metadata for ``HeadModel`` to cut its crops the same way.

    appliance train-head --data runs/dataset-h2 --out models/easyvis-head.onnx --minutes 20
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import cv2
import numpy as np

from appliance.errors import ApplianceError
from appliance.skeleton import GRASPER, HEAD_SLOTS, JAW_A, JAW_B, SHAFT, WRIST
from appliance.detect.head import CROP, SCALED, CropGeometry, add_peaks, crop_transform, cut, to_crop, write_geometry

# the pose model's errors, as the crops are jittered with them: the wrist (crop px, so in image
# px it grows with the head), the shaft direction, and log(jaw reach) (S4, stage-6 pose model:
# its wrist -> jaw-midpoint distance is 0.24 off in log, median 0.006)
CENTRE_SIGMA_PX, ANGLE_SIGMA_DEG, SCALE_SIGMA = 5.0, 8.0, 0.25


def _labels(path: Path, w: int, h: int) -> list[np.ndarray]:
    """Grasper keypoints (4, 3) x y v in px from one Ultralytics pose label file."""
    out = []
    for line in path.read_text().splitlines():
        v = np.array(line.split(), float)
        if v.size == 17 and int(v[0]) == GRASPER:
            kp = v[5:].reshape(4, 3)
            kp[:, 0] *= w
            kp[:, 1] *= h
            out.append(kp)
    return out


def samples(data: Path, split: str, jitter: int, seed: int, limit: int = 0,
            geometry: CropGeometry = SCALED):
    """(N, 96, 96, 3) uint8 crops and (N, 3, 2) float32 targets (wrist, jaw A, jaw B crop px)."""
    rng = np.random.default_rng(seed)
    images = sorted((Path(data) / "images" / split).glob("*.jpg"))
    if not images:
        raise ApplianceError(f"{data}/images/{split}: no images; make the dataset with `appliance dataset synth`")
    if limit:
        images = images[:limit]
    crops, targets = [], []
    for im_path in images:
        lab = Path(data) / "labels" / split / (im_path.stem + ".txt")
        if not lab.is_file():
            continue
        im = cv2.imread(str(im_path), cv2.IMREAD_COLOR)
        h, w = im.shape[:2]
        for kp in _labels(lab, w, h):
            if (kp[list(HEAD_SLOTS), 2] == 0).any():
                continue
            wrist = kp[WRIST, :2]
            ref = kp[SHAFT, :2] if kp[SHAFT, 2] > 0 else None
            axis = wrist - ref if ref is not None else (kp[JAW_A, :2] + kp[JAW_B, :2]) / 2 - wrist
            if np.hypot(*axis) < 2:
                continue
            base = np.arctan2(axis[1], axis[0])
            conf = np.array([1.0, 1.0, 1.0, 0.0])
            mid = (kp[JAW_A, :2] + kp[JAW_B, :2]) / 2
            for _ in range(jitter):
                ang = base + np.radians(rng.normal(0, ANGLE_SIGMA_DEG))
                # the scale the detector's jaws would give: the labelled ones, their reach misjudged
                seen = wrist + (mid - wrist) * float(np.exp(rng.normal(0, SCALE_SIGMA)))
                s = geometry.scale(np.array([seen, seen, wrist, wrist]), conf, 0.5)
                M = crop_transform(wrist + rng.normal(0, CENTRE_SIGMA_PX, 2) / s, np.array([np.cos(ang), np.sin(ang)]),
                                   scale=s, ahead=geometry.ahead_px)
                q = to_crop(M, kp[list(HEAD_SLOTS), :2])          # the head model's order
                if not ((q > 1) & (q < CROP - 1)).all():
                    continue
                if q[1, 0] > q[2, 0]:      # jaw A is the tip left in the crop (dataset.order_jaws)
                    q[[1, 2]] = q[[2, 1]]
                crops.append(cut(im, M))
                targets.append(q)
    if not crops:
        raise ApplianceError(f"{data}/labels/{split}: no grasper with its wrist and both jaw tips labelled")
    return np.stack(crops), np.stack(targets).astype(np.float32)


def _net(width: int = 16):
    import torch
    import torch.nn as nn

    def block(i, o, s):
        return nn.Sequential(nn.Conv2d(i, o, 3, s, 1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
                             nn.Conv2d(o, o, 3, 1, 1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True))

    class HeadNet(nn.Module):
        """Encoder to 6x6, decoder back to 24x24 with skips; 3 heatmaps; soft-argmax -> crop px."""

        def __init__(self):
            super().__init__()
            c1, c2, c3, c4, c5, c6 = (width * m for m in (1, 2, 4, 6, 3, 2))
            self.e1, self.e2, self.e3, self.e4 = block(3, c1, 2), block(c1, c2, 2), block(c2, c3, 2), block(c3, c4, 2)
            self.d3, self.d2 = block(c4 + c3, c5, 1), block(c5 + c2, c6, 1)
            self.out = nn.Conv2d(c6, 3, 1)
            n = CROP // 4
            g = (torch.arange(n, dtype=torch.float32) + 0.5) * 4.0     # cell centres, crop px
            self.register_buffer("gx", g.repeat(n))
            self.register_buffer("gy", g.repeat_interleave(n))

        def forward(self, x):
            up = nn.functional.interpolate
            e1 = self.e1(x)
            e2 = self.e2(e1)
            e3 = self.e3(e2)
            e4 = self.e4(e3)
            d3 = self.d3(torch.cat([up(e4, scale_factor=2.0, mode="nearest"), e3], 1))
            d2 = self.d2(torch.cat([up(d3, scale_factor=2.0, mode="nearest"), e2], 1))
            h = self.out(d2).flatten(2).softmax(-1)                     # (N, 3, 576)
            return torch.stack([(h * self.gx).sum(-1), (h * self.gy).sum(-1)], -1)   # (N, 3, 2)

    return HeadNet()


def _errors(pred: np.ndarray, target: np.ndarray) -> dict:
    """Median px error of the wrist and of the jaw tips (either order)."""
    d = np.linalg.norm(pred - target, axis=-1)
    sw = np.linalg.norm(pred[:, [0, 2, 1]] - target, axis=-1)
    jaw = np.minimum(d[:, 1:].mean(1), sw[:, 1:].mean(1))
    return {"wrist_px": float(np.median(d[:, 0])), "jaw_px": float(np.median(jaw)), "n": int(len(d))}


def train(data: Path, out: Path, minutes: float, seed: int = 0, jitter: int = 4,
          val_split: str = "S4", width: int = 16, log=print, geometry: CropGeometry = SCALED) -> dict:
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(2)
    t0 = time.time()
    X, Y = samples(data, "train", jitter, seed, geometry=geometry)
    Xv, Yv = samples(data, val_split, 1, seed + 1, geometry=geometry)
    log(f"head samples: {len(X)} train, {len(Xv)} {val_split} ({time.time() - t0:.0f} s)")
    net = _net(width)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    budget, batch, step = minutes * 60, 64, 0
    rng = np.random.default_rng(seed)

    def tensor(x):
        return torch.from_numpy(np.ascontiguousarray(x[..., ::-1].transpose(0, 3, 1, 2))).float() / 255.0

    def predict(x):
        net.eval()
        with torch.no_grad():
            return np.concatenate([net(tensor(x[i:i + 256])).numpy() for i in range(0, len(x), 256)])

    t_train, epoch, history = time.time(), 0, []
    while time.time() - t_train < budget:
        net.train()
        order = rng.permutation(len(X))
        for i in range(0, len(order) - batch + 1, batch):
            frac = min(1.0, (time.time() - t_train) / budget)
            for g in opt.param_groups:
                g["lr"] = 2e-3 * (0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * frac)))   # cosine to 2 %
            idx = order[i:i + batch]
            x = tensor(X[idx])
            x = x * torch.empty(len(idx), 1, 1, 1).uniform_(0.7, 1.3)            # exposure
            loss = (net(x) - torch.from_numpy(Y[idx])).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            if time.time() - t_train >= budget:
                break
        epoch += 1
        ev = _errors(predict(Xv), Yv)
        history.append({"epoch": epoch, "loss": float(loss.detach()), **ev})
        log(f"head epoch {epoch}: loss {float(loss.detach()):.2f} px, {val_split} wrist {ev['wrist_px']:.2f} px, "
            f"jaw {ev['jaw_px']:.2f} px ({time.time() - t0:.0f} s)")
    net.eval()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(net, torch.zeros(1, 3, CROP, CROP), str(out), input_names=["crops"],
                      output_names=["keypoints"], dynamic_axes={"crops": {0: "n"}, "keypoints": {0: "n"}},
                      opset_version=17, dynamo=False)
    write_geometry(out, geometry)   # the crops it was trained on, for HeadModel to cut the same
    add_peaks(out)                  # how sure it is: the guided stage stops following a lost head
    from appliance.lab.train import sha256

    report = {"model": str(out), "sha256": sha256(out),
              "parameters": int(sum(p.numel() for p in net.parameters())), "train_samples": len(X),
              "val_split": val_split, "val_samples": len(Xv), "minutes": (time.time() - t_train) / 60,
              "epochs": epoch, "steps": step, "seed": seed, "jitter": jitter, "width": width,
              "jitter_sigma": {"centre_crop_px": CENTRE_SIGMA_PX, "angle_deg": ANGLE_SIGMA_DEG, "log_jaw_reach": SCALE_SIGMA},
              "geometry": dataclasses.asdict(geometry),
              "final": history[-1] if history else None, "history": history}
    out.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    return report
