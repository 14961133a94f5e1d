"""Training data mixed from several datasets by ratio: ``appliance train --data real+synthetic
--ratio 1:3`` trains on a quarter real images and three quarters synthetic ones each epoch.

The mix is an Ultralytics image list (``train.txt``, one image path a line; the labels are found
beside them as ever, ``images/`` -> ``labels/``) and a ``data.yaml`` in a folder of the run. Its
length is that of all the training images together (or ``images``); a dataset's share of it is
drawn from its own training images, each as often as the share needs, the few real images
repeated and the many synthetic ones sampled. Validation is the first dataset's, unless ``val``
names another folder of images.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from appliance.lab.labels_io import IMAGE_SUFFIXES, DatasetError, read_data_yaml, write_data_yaml


def parse(data: str, ratio: str | None) -> list[tuple[Path, float]]:
    """``"a+b"`` and ``"1:3"`` -> [(a, 1.0), (b, 3.0)]; no ratio: every dataset by its size."""
    paths = [Path(p) for p in data.split("+") if p]
    if ratio is None:
        return [(p, 0.0) for p in paths]
    try:
        weights = [float(r) for r in ratio.split(":")]
    except ValueError:
        raise DatasetError(f"--ratio {ratio!r}: give one number per dataset, e.g. 1:3") from None
    if len(weights) != len(paths) or any(w < 0 for w in weights) or not sum(weights):
        raise DatasetError(f"--ratio {ratio}: {len(weights)} shares for {len(paths)} datasets ({data}); "
                           "give one share, 0 or more, per dataset, not all 0")
    return list(zip(paths, weights))


def train_images(data: Path) -> list[Path]:
    """A dataset's training images (its data.yaml's ``train``, default images/train)."""
    data = Path(data)
    meta = read_data_yaml(data / "data.yaml") if (data / "data.yaml").exists() else {}
    train = Path(str(meta.get("train", "images/train")))
    folder = train if train.is_absolute() else data / train
    if folder.suffix == ".txt":
        return [Path(line) for line in folder.read_text().split() if line]
    if not folder.is_dir():
        raise DatasetError(f"{data}: no training images at {folder}; make them with `appliance dataset "
                           "synth` or `appliance dataset import`")
    return sorted(p.resolve() for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def mix(datasets: list[tuple[Path, float]], out: Path, images: int | None = None, val: Path | None = None,
        seed: int = 0) -> Path:
    """Write the mix into folder ``out`` (module docstring); returns it (it holds data.yaml)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pools = [(Path(d), w, train_images(d)) for d, w in datasets]
    for d, _, pool in pools:
        if not pool:
            raise DatasetError(f"{d}: its training split has no images")
    total = images or sum(len(p) for _, _, p in pools)
    weights = np.array([w if w > 0 or all(x == 0 for _, x, _ in pools) else 0.0 for _, w, _ in pools], float)
    if not weights.any():
        weights = np.array([len(p) for _, _, p in pools], float)
    counts = np.floor(total * weights / weights.sum()).astype(int)
    counts[np.argmax(weights)] += total - counts.sum()
    rng = np.random.default_rng(seed)
    lines, report = [], []
    for (d, w, pool), n in zip(pools, counts):
        reps, rest = divmod(int(n), len(pool))
        picked = list(pool) * reps + [pool[i] for i in rng.choice(len(pool), rest, replace=False)]
        lines += [str(p) for p in picked]
        report.append({"data": str(d.resolve()), "share": float(w), "images": len(pool), "drawn": int(n)})
    rng.shuffle(lines)
    (out / "train.txt").write_text("\n".join(lines) + "\n")
    first = pools[0][0]
    if val is None:
        meta = read_data_yaml(first / "data.yaml") if (first / "data.yaml").exists() else {}
        v = Path(str(meta.get("val", "images/S4")))
        val = v if v.is_absolute() else first / v
    (out / "data.yaml").unlink(missing_ok=True)
    path = write_data_yaml(out)
    text = path.read_text().replace('train: "images/train"', f'train: "{(out / "train.txt").resolve()}"')
    text = text.replace('val: "images/S4"', f'val: "{Path(val).resolve()}"').replace(
        'val: "images/train"', f'val: "{Path(val).resolve()}"')
    path.write_text(text.replace("(appliance dataset import)", "(appliance train --data A+B: a mix)"))
    (out / "mix.json").write_text(json.dumps({"datasets": report, "images": int(total),
                                              "val": str(Path(val).resolve()), "seed": seed}, indent=2))
    return out
