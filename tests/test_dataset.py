"""The ST-Pose-style dataset: Ultralytics pose format, masks, the paper's augmentations."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from appliance.lab.dataset import VARIANTS, Instance, _read_labels, crop_instances, head_box, head_crops, relabel, synth


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    counts = synth(out, images=10, seed=3, val_images=5, progress=None)
    return out, counts


def test_layout_and_yaml(ds):
    out, counts = ds
    text = (out / "data.yaml").read_text()
    assert "kpt_shape: [4, 3]" in text and "flip_idx: [1, 0, 2, 3]" in text
    assert 'names: ["grasper", "bean"]' in text
    assert len(list((out / "images" / "train").glob("*.jpg"))) == 10
    for v in VARIANTS:
        assert len(list((out / "images" / v).glob("*.jpg"))) == 5
        assert sorted(p.read_text() for p in (out / "labels" / v).glob("*.txt")) == \
            sorted(p.read_text() for p in (out / "labels" / "S1").glob("*.txt"))
    assert len(list((out / "masks" / "train").glob("*_object.png"))) == 10
    assert len(list((out / "masks" / "train").glob("*_marker.png"))) == 10


def test_labels_are_consistent(ds):
    out, _ = ds
    n_tools = 0
    for lab in (out / "labels" / "train").glob("*.txt"):
        for line in lab.read_text().splitlines():
            v = np.array(line.split(), float)
            assert v.size == 5 + 12
            cls, (cx, cy, w, h) = int(v[0]), v[1:5]
            e = 1e-5
            assert cls in (0, 1) and -e <= cx - w / 2 and cx + w / 2 <= 1 + e and -e <= cy - h / 2 and cy + h / 2 <= 1 + e
            kp = v[5:].reshape(4, 3)
            assert set(np.unique(kp[:, 2])) <= {0, 1, 2}
            assert np.all(kp[kp[:, 2] == 0, :2] == 0)
            if cls == 1:  # a bean carries its centre in all four slots
                assert np.all(kp == kp[0])
            else:
                n_tools += 1
                seen = kp[:3][kp[:3, 2] == 2, :2]
                # the head box holds the visible jaws and wrist (2 px slack at 640x480)
                sx, sy = 2 / 640, 2 / 480
                assert np.all(np.abs(seen[:, 0] - cx) <= w / 2 + sx) and np.all(np.abs(seen[:, 1] - cy) <= h / 2 + sy)
    assert n_tools >= 3


def test_marker_and_background_substitution(ds):
    out, _ = ds
    stem = sorted((out / "images" / "S1").glob("*.jpg"))[0].stem
    s1, s2, s3 = (cv2.imread(str(out / "images" / v / f"{stem}.jpg")).astype(int) for v in ("S1", "S2", "S3"))
    marker = cv2.imread(str(out / "masks" / "S1" / f"{stem}_marker.png"), cv2.IMREAD_GRAYSCALE) > 0
    objects = cv2.imread(str(out / "masks" / "S1" / f"{stem}_object.png"), cv2.IMREAD_GRAYSCALE) > 0
    far = cv2.dilate(marker.astype(np.uint8), np.ones((15, 15), np.uint8)) == 0
    # S2 changes the marker and (JPEG aside) nothing far from it
    assert np.abs(s2 - s1)[far].mean() < 2.0
    if marker.sum() > 20:
        assert np.abs(s2 - s1)[marker].mean() > 10.0
    # S3 replaces the background and keeps the objects
    bg = ~cv2.dilate(objects.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    assert np.abs(s3 - s1)[bg].mean() > 15.0
    inner = cv2.erode(objects.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    if inner.sum() > 50:
        assert np.abs(s3 - s1)[inner].mean() < 6.0


def test_head_box():
    mask = np.zeros((480, 640), bool)
    mask[100:140, 0:400] = True  # a shaft across the image to its left edge, head at x ~ 380
    kp = np.array([[390, 110, 2], [392, 130, 2], [370, 120, 2], [330, 120, 2]], float)
    box = head_box(mask, kp)
    assert box[0] > 300 and box[2] <= 400  # not the whole shaft
    assert head_box(mask, np.zeros((4, 3))) is None


def test_relabel_round_trip(ds, tmp_path):
    out, _ = ds
    (out / "labels" / "train.cache").write_bytes(b"ultralytics cache")
    counts = relabel(out, tmp_path / "head")
    assert counts["grasper"] + counts["dropped"] >= 3
    a = sorted((out / "labels" / "train").glob("*.txt"))
    b = sorted((tmp_path / "head" / "labels" / "train").glob("*.txt"))
    assert [p.name for p in a] == [p.name for p in b]
    # Ultralytics' label caches beside the split folders are not splits
    assert sorted(p.name for p in (tmp_path / "head" / "labels").iterdir()) == ["S1", "S2", "S3", "S4", "train"]
    # synth already writes head boxes: relabelling it changes nothing
    assert [p.read_text() for p in a] == [p.read_text() for p in b]


def test_crop_instances_shift_clip_and_drop():
    tool = Instance(0, np.array([100., 100., 200., 180.]),
                    np.array([[190, 170, 2], [195, 160, 2], [150, 140, 1], [105, 105, 2]], float))
    bean = Instance(1, np.array([10., 10., 20., 20.]), np.tile([15., 15., 2.], (4, 1)))
    edge = Instance(1, np.array([298., 50., 310., 60.]), np.tile([304., 55., 2.], (4, 1)))  # 1/6 inside
    (t,) = crop_instances([tool, bean, edge], 120, 90, 180, 150)
    np.testing.assert_allclose(t.box, [0, 10, 80, 90])
    np.testing.assert_allclose(t.keypoints, [[70, 80, 2], [75, 70, 2], [30, 50, 1], [0, 0, 0]])
    # a grasper whose jaws and wrist are all outside is no grasper in the window
    assert crop_instances([tool], 170, 0, 100, 120) == []


def test_head_crops_are_native_pixels_of_the_frame(ds, tmp_path):
    out, _ = ds
    import shutil

    data = tmp_path / "crops"
    shutil.copytree(out, data)
    info = head_crops(data, size=(320, 256), seed=1)
    crops = sorted((data / "labels" / "train").glob("crop1_*.txt"))
    assert info["crops"] == len(crops) >= 3
    for lab in crops:
        img = cv2.imread(str(data / "images" / "train" / f"{lab.stem}.jpg"))
        assert img.shape == (256, 320, 3)
        full = cv2.imread(str(data / "images" / "train" / f"{lab.stem.split('_', 1)[1]}.jpg"))
        # the crop is a window of the frame, unscaled: find it there exactly
        res = cv2.matchTemplate(full, img, cv2.TM_SQDIFF_NORMED)
        _, _, (x0, y0), _ = cv2.minMaxLoc(res)
        assert res.min() < 0.01
        got = _read_labels(lab, 320, 256)
        want = crop_instances(_read_labels(data / "labels" / "train" / f"{lab.stem.split('_', 1)[1]}.txt", 640, 480),
                              x0, y0, 320, 256)
        assert [g.cls for g in got] == [w.cls for w in want] and 0 in [g.cls for g in got]
        for g, w in zip(got, want):
            np.testing.assert_allclose(g.box, w.box, atol=0.01)
            np.testing.assert_allclose(g.keypoints, w.keypoints, atol=0.01)
    # running it again cuts from the originals (same names), not crops of crops
    head_crops(data, size=(320, 256), seed=1)
    assert len(list((data / "labels" / "train").glob("crop*.txt"))) == len(crops)
    assert all(not p.name.startswith("crop_crop_") for p in (data / "labels" / "train").glob("*"))


def test_jaw_a_is_left_of_the_shaft_axis():
    from appliance.lab.dataset import order_jaws

    # shaft from the upper right down to the wrist at (100, 100)
    kp = np.array([[90, 120, 2], [80, 95, 2], [100, 100, 2], [150, 50, 2]], float)
    for given in (kp, kp[[1, 0, 2, 3]]):
        np.testing.assert_array_equal(order_jaws(given)[:2], [[80, 95, 2], [90, 120, 2]])
    # mirrored (x -> 640 - x): the sides swap, as flip_idx swaps the slots
    m = kp.copy()
    m[:, 0] = 640 - m[:, 0]
    np.testing.assert_array_equal(order_jaws(m)[:2], [[550, 120, 2], [560, 95, 2]])
    # no shaft point in the image: the axis is wrist -> jaw midpoint, same answer
    k = kp.copy()
    k[3] = 0
    np.testing.assert_array_equal(order_jaws(k)[:2], [[80, 95, 2], [90, 120, 2]])
    # a jaw outside the image: nothing to order
    k = kp.copy()
    k[0] = 0
    np.testing.assert_array_equal(order_jaws(k), k)


def test_synth_labels_have_ordered_jaws(ds):
    from appliance.lab.dataset import order_jaws, order_labels

    out, _ = ds
    n = 0
    for lab in (out / "labels" / "train").glob("*.txt"):
        for inst in _read_labels(lab, 640, 480):
            if inst.cls == 0:
                np.testing.assert_allclose(order_jaws(inst.keypoints), inst.keypoints, atol=1e-3)
                n += 1
    assert n >= 3
    assert order_labels(out)["swapped"] == 0      # already ordered: nothing to rewrite


def test_augment_choices_keep_the_scenes(ds, tmp_path):
    """M1 (no substitution) and M4 hold the same scenes and labels; only M4's pixels differ,
    and only where a substitution was drawn."""
    from appliance.lab.dataset import AUGMENTS

    both, _ = ds
    none = tmp_path / "none"
    synth(none, images=10, seed=3, val_images=5, augment_p=AUGMENTS["none"], progress=None)
    names = sorted(p.name for p in (both / "labels" / "train").glob("*.txt"))
    assert names == sorted(p.name for p in (none / "labels" / "train").glob("*.txt"))
    assert all((both / "labels" / "train" / n).read_text() == (none / "labels" / "train" / n).read_text()
               for n in names)
    differ = [n for n in names
              if not np.array_equal(cv2.imread(str(both / "images" / "train" / n.replace(".txt", ".jpg"))),
                                    cv2.imread(str(none / "images" / "train" / n.replace(".txt", ".jpg"))))]
    assert 0 < len(differ) < len(names)
    assert '"marker": 0.0' in (none / "dataset.json").read_text()
