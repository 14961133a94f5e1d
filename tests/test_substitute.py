"""The paper's substitutions on imported images, as dataset synth makes them on its own."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from appliance.lab.dataset import synth
from appliance.lab.exchange import export_dataset, import_dataset
from appliance.lab.labels_io import read_split


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    synth(out, images=3, seed=5, val_images=3, progress=None)
    return out


@pytest.fixture(scope="module")
def imported_val(synthetic, tmp_path_factory):
    """The synthetic S1 exported as COCO, as a labelling tool would hand it back, imported as val."""
    tmp = tmp_path_factory.mktemp("val")
    export_dataset(synthetic, "S1", "coco", tmp / "coco")
    counts = import_dataset("coco", tmp / "coco", tmp / "data", split="val")
    return tmp / "data", counts


def _img(data, split, name):
    return cv2.imread(str(data / "images" / split / name)).astype(int)


def test_val_import_makes_s1_to_s4_with_the_same_labels(imported_val):
    data, counts = imported_val
    assert counts["split"] == "S1" and counts["variants"]["images"] == 3
    for v in ("S1", "S2", "S3", "S4"):
        assert sorted(p.name for p in (data / "images" / v).iterdir()) == sorted(
            p.name for p in (data / "images" / "S1").iterdir())
        assert [p.read_text() for p in sorted((data / "labels" / v).iterdir())] == \
            [p.read_text() for p in sorted((data / "labels" / "S1").iterdir())]


def test_background_substitution_keeps_the_objects_and_marker_substitution_only_the_band(imported_val):
    data, _ = imported_val
    item = next(it for it in read_split(data, "S1") if it.has_masks and it.marker is not None and it.marker.any())
    fg = np.zeros((item.height, item.width), bool)
    for lab in item.labels:
        fg |= lab.mask
    s1, s2, s3 = (_img(data, v, item.name) for v in ("S1", "S2", "S3"))
    grown = cv2.dilate(fg.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.abs(s3 - s1)[fg & ~cv2.dilate((~fg).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)].mean() < 4
    assert np.abs(s3 - s1)[~grown].mean() > 20
    band = cv2.dilate(item.marker.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert np.abs(s2 - s1)[band].mean() > 5 * max(1.0, np.abs(s2 - s1)[~band].mean())


def test_training_import_adds_substituted_copies_with_the_labels(synthetic, tmp_path):
    export_dataset(synthetic, "train", "cvat", tmp_path / "cvat")
    counts = import_dataset("cvat", tmp_path / "cvat", tmp_path / "data", split="train", copies=2, seed=1)
    sub = counts["substituted"]
    masked = sum(it.has_masks for it in read_split(synthetic, "train"))
    assert sub["copies"] == 2 * masked and sub["background"] + sub["marker"] >= sub["copies"]
    for k in range(2):
        for lab in (tmp_path / "data" / "labels" / "train").glob("train_*.txt"):
            assert (lab.parent / f"sub{k}_{lab.name}").read_text() == lab.read_text()
            assert (tmp_path / "data" / "masks" / "train" / f"sub{k}_{lab.stem}_object.png").exists()
    # a second augment pass does not copy the copies
    from appliance.lab.substitute import augment

    assert augment(tmp_path / "data", "train", copies=1)["images"] == masked
