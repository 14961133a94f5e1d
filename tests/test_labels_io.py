"""Import and export of labelled images: round trips in each format, and the checks on the way in."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from appliance.lab.coco_io import coco_document, read_coco, rle_decode, rle_encode
from appliance.lab.cvat_io import mask_to_rle, read_cvat, rle_to_mask
from appliance.lab.exchange import export_dataset, import_dataset
from appliance.lab.labels_io import DatasetError, Label, LabelledImage, check, read_split, write_split
from appliance.skeleton import BEAN, GRASPER

W, H = 96, 72


def _disc(cx, cy, r):
    yy, xx = np.mgrid[0:H, 0:W]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def _items(folder: Path) -> list[LabelledImage]:
    """Three images: masked objects and a marker; no objects; objects without masks."""
    rng = np.random.default_rng(0)
    paths = []
    for n in range(3):
        p = folder / f"img{n}.jpg"
        cv2.imwrite(str(p), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        paths.append(p)
    tool = np.zeros((H, W), bool)
    cv2.fillPoly(tool.view(np.uint8), [np.array([[20, 10], [60, 40], [55, 48], [15, 18]])], 1)
    marker = np.zeros((H, W), bool)
    marker[14:18, 22:30] = True
    kp = np.array([[52.5, 44.25, 2], [57.0, 40.0, 1], [44.0, 34.0, 2], [25.0, 16.0, 2]])
    grasper = Label(GRASPER, np.array([15.0, 10.0, 61.0, 49.0]), kp, tool & ~marker | marker, "a grasper")
    bean = Label(BEAN, np.array([70.0, 50.0, 81.0, 61.0]), np.tile([75.0, 55.0, 2], (4, 1)), _disc(75, 55, 5),
                 "a bean")
    return [check(LabelledImage("img0.jpg", paths[0], W, H, (grasper, bean), marker, "test")),
            check(LabelledImage("img1.jpg", paths[1], W, H, (), None, "test")),
            check(LabelledImage("img2.jpg", paths[2], W, H,
                                (Label(GRASPER, grasper.box, kp, None, "g"),
                                 Label(BEAN, bean.box, bean.keypoints, None, "b")), None, "test"))]


@pytest.fixture
def layout(tmp_path) -> Path:
    src = tmp_path / "src"
    src.mkdir()
    data = tmp_path / "data"
    write_split(_items(src), data, "train")
    return data


def _same(a: Path, b: Path, split: str = "train") -> None:
    ia, ib = read_split(a, split), read_split(b, split)
    assert [i.name for i in ia] == [i.name for i in ib]
    for x, y in zip(ia, ib):
        assert len(x.labels) == len(y.labels)
        for la, lb in zip(x.labels, y.labels):
            assert la.cls == lb.cls
            np.testing.assert_allclose(la.box, lb.box, atol=2e-3)
            np.testing.assert_allclose(la.keypoints, lb.keypoints, atol=2e-3)
            assert (la.mask is None) == (lb.mask is None)
            if la.mask is not None:
                assert np.array_equal(la.mask, lb.mask)
        assert (x.marker is None) == (y.marker is None)
        if x.marker is not None:
            assert np.array_equal(x.marker, y.marker)
    for name in ("img0_object.png", "img0_marker.png"):
        assert np.array_equal(cv2.imread(str(a / "masks" / split / name)), cv2.imread(str(b / "masks" / split / name)))
    assert not (b / "masks" / split / "img2_object.png").exists()


@pytest.mark.parametrize("fmt", ["coco", "cvat", "yolo"])
def test_export_then_import_gives_back_the_labels_and_masks(layout, tmp_path, fmt):
    r = export_dataset(layout, "train", fmt, tmp_path / "out")
    assert r == {"images": 3, "objects": 4, "masked": 1, "written": r["written"]}
    back = tmp_path / "back"
    counts = import_dataset(fmt, tmp_path / "out", back, "train", copies=0)
    assert counts["images"] == 3 and counts["grasper"] == 2 and counts["bean"] == 2 and counts["masked"] == 1
    _same(layout, back)
    assert (back / "data.yaml").read_text().count("kpt_shape: [4, 3]") == 1


def test_the_layout_keeps_each_label_with_its_own_mask(layout):
    img0 = read_split(layout, "train")[0]
    objects = cv2.imread(str(layout / "masks" / "train" / "img0_object.png"), cv2.IMREAD_GRAYSCALE)
    assert set(np.unique(objects)) == {0, 1, 100}
    assert np.array_equal(img0.labels[0].mask, objects == 1) and np.array_equal(img0.labels[1].mask, objects == 100)


def test_rle_matches_pycocotools():
    mask_api = pytest.importorskip("pycocotools.mask")
    rng = np.random.default_rng(1)
    for t in range(50):
        h, w = (int(v) for v in rng.integers(1, 30, 2))
        m = rng.random((h, w)) < rng.random()
        ref = mask_api.encode(np.asfortranarray(m.astype(np.uint8)))
        assert rle_encode(m)["counts"] == ref["counts"].decode()
        assert np.array_equal(rle_decode({"size": [h, w], "counts": ref["counts"].decode()}), m)
        assert np.array_equal(mask_api.decode(rle_encode(m) | {"counts": rle_encode(m)["counts"].encode()}), m)


def test_cvat_rle_runs_over_the_masks_box():
    m = np.zeros((H, W), bool)
    m[5:8, 10:12] = True
    m[6, 13] = True
    runs, left, top, width, height = mask_to_rle(m)
    assert (left, top, width, height) == (10, 5, 4, 3)
    assert runs == [0, 2, 2, 2, 1, 3, 2]      # row by row: 1100 1101 1100
    assert np.array_equal(rle_to_mask(runs, left, top, width, height, W, H), m)


def _coco(tmp_path, items, edit) -> Path:
    doc = coco_document(items)
    edit(doc)
    (tmp_path / "images").mkdir(exist_ok=True)
    for it in items:
        cv2.imwrite(str(tmp_path / "images" / it.name), cv2.imread(str(it.path)))
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(doc))
    return path


def test_coco_polygons_read_as_opencv_fills_them(tmp_path):
    items = _items(tmp_path)[:1]

    def poly(doc):
        doc["annotations"][0]["segmentation"] = [[10, 10, 30, 10, 30, 20, 10, 20]]
        doc["annotations"][1]["segmentation"] = [[70, 50, 80, 50, 80, 60, 70, 60]]
    it = read_coco(_coco(tmp_path, items, poly))[0]
    assert it.labels[0].mask.sum() == 21 * 11 and it.labels[0].mask[10:21, 10:31].all()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["categories"][0].update(keypoints=["wrist", "jaw_a", "jaw_b", "shaft"]),
     "ann.json: category 'grasper' (id 1) has keypoints ['wrist', 'jaw_a', 'jaw_b', 'shaft']; the skeleton is "
     "['jaw_a', 'jaw_b', 'wrist', 'shaft'], 4 in this order"),
    (lambda d: d["categories"][1].update(keypoints=["centre"]),
     "ann.json: category 'bean' (id 2) has keypoints ['centre']; the skeleton is "
     "['jaw_a', 'jaw_b', 'wrist', 'shaft'], 4 in this order"),
    (lambda d: d["annotations"][0].update(bbox=[50.0, 10.0, 60.0, 20.0]),
     "ann.json: image 'img0.jpg', annotation 1 (grasper): box [50.0, 10.0, 110.0, 30.0] (x0, y0, x1, y1) "
     "reaches outside the 96x72 image"),
    (lambda d: d["annotations"][1]["segmentation"].update(size=[48, 64]),
     "ann.json: image 'img0.jpg', annotation 2 (bean): mask is 64x48, the image is 96x72"),
    (lambda d: d["annotations"][0].update(keypoints=d["annotations"][0]["keypoints"][:9]),
     "ann.json: image 'img0.jpg', annotation 1 (grasper): 3 keypoints; the skeleton has 4: jaw_a, jaw_b, "
     "wrist, shaft"),
    (lambda d: d["annotations"][0]["keypoints"].__setitem__(6, 120.0),
     "ann.json: image 'img0.jpg', annotation 1 (grasper): keypoint wrist at (120.0, 34.0) is outside the 96x72 "
     "image; mark it outside (visibility 0)"),
    (lambda d: d["annotations"][0].update(segmentation=[]),
     "ann.json: image 'img0.jpg': 1 of 2 objects have a mask; give every object a mask or none (background "
     "substitution paints over what no mask holds)"),
    (lambda d: d["categories"].append({"id": 9, "name": "scissors", "keypoints": []}),
     "ann.json: category 'scissors' (id 9) is not one of grasper, bean or marker; rename it, or drop its "
     "annotations"),
    (lambda d: [d["images"][0].update(width=100)] + [a.update(segmentation=[]) for a in d["annotations"]],
     "ann.json: image 'img0.jpg': the file is 96x72, the labels say 100x72"),
])
def test_coco_errors_name_the_file_the_image_and_the_label(tmp_path, edit, message):
    path = _coco(tmp_path, _items(tmp_path)[:1], edit)
    with pytest.raises(DatasetError) as e:
        read_coco(path)
    assert str(e.value) == f"{tmp_path}/{message}"


def _cvat(tmp_path, edit) -> Path:
    from appliance.lab.cvat_io import cvat_document

    items = _items(tmp_path)[:1]
    tree = cvat_document(items)
    edit(tree.getroot().find("image"))
    (tmp_path / "images").mkdir(exist_ok=True)
    cv2.imwrite(str(tmp_path / "images" / "img0.jpg"), cv2.imread(str(items[0].path)))
    path = tmp_path / "annotations.xml"
    tree.write(path)
    return path


def _drop_point(name):
    def edit(image):
        sk = image.find("skeleton")
        sk.remove(next(p for p in sk if p.get("label") == name))
    return edit


@pytest.mark.parametrize("edit, message", [
    (_drop_point("shaft"), "annotations.xml: image 'img0.jpg', group 1 (grasper): skeleton has 3 of the 4 "
                           "keypoints; missing shaft"),
    (lambda im: im.find("skeleton").find("points").set("label", "tip"),
     "annotations.xml: image 'img0.jpg', group 1 (grasper): skeleton point 'tip' is not one of the skeleton's "
     "jaw_a, jaw_b, wrist, shaft"),
    (lambda im: im.find("box").set("xbr", "200"),
     "annotations.xml: image 'img0.jpg', group 1 (grasper): box [15.0, 10.0, 200.0, 49.0] (x0, y0, x1, y1) "
     "reaches outside the 96x72 image"),
    (lambda im: im.find("mask").set("width", "95"),
     "annotations.xml: image 'img0.jpg', group 1 (grasper): mask is corrupt (its runs cover 1794 pixels, not "
     "its 95 x 39 box)"),
    (lambda im: im.find("box").set("label", "bean"),
     "annotations.xml: image 'img0.jpg', group 1: shapes of bean and grasper in one group; one group is one object"),
    (lambda im: [im.remove(e) for e in list(im) if e.get("group_id") == "1" and e.tag != "box"],
     "annotations.xml: image 'img0.jpg', group 1 (grasper): no skeleton; a grasper is labelled by its 4 "
     "keypoints (jaw_a, jaw_b, wrist, shaft)"),
])
def test_cvat_errors_name_the_file_the_image_and_the_label(tmp_path, edit, message):
    with pytest.raises(DatasetError) as e:
        read_cvat(_cvat(tmp_path, edit))
    assert str(e.value) == f"{tmp_path}/{message}"


def test_cvat_grasper_without_a_box_gets_the_head_box_and_a_bean_its_mask_box(tmp_path):
    def strip(im):
        for e in [e for e in im if e.tag == "box"]:
            im.remove(e)
    it = read_cvat(_cvat(tmp_path, strip))[0]
    g, b = it.labels
    kp = g.keypoints[g.keypoints[:, 2] > 0, :2]
    assert (g.box[:2] <= kp.min(0)).all() and (g.box[2:] >= kp.max(0)).all()
    ys, xs = np.nonzero(_disc(75, 55, 5))
    np.testing.assert_array_equal(b.box, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])


@pytest.mark.parametrize("line, message", [
    ("0 0.5 0.5 0.2 0.2 0.1 0.1 2", "img0.txt: line 1: 8 columns, expected 17 (class, box cx cy w h, 4 keypoints "
                                    "x y v: jaw_a, jaw_b, wrist, shaft)"),
    ("3 " + " ".join(["0.5"] * 16), "img0.txt: line 1: class 3 is not one of 0 grasper, 1 bean"),
    ("0 0.9 0.5 0.4 0.2 " + " ".join(["0.5 0.5 2"] * 4),
     "img0.txt: image 'img0.jpg', line 1 (grasper): box [67.2, 28.8, 105.6, 43.2] (x0, y0, x1, y1) reaches "
     "outside the 96x72 image"),
    ("0 0.5 0.5 0.2 0.2 " + " ".join(["0.5 0.5 3"] * 4),
     "img0.txt: image 'img0.jpg', line 1 (grasper): keypoint jaw_a has visibility 3; use 0 (outside the image), "
     "1 (occluded) or 2 (visible)"),
])
def test_yolo_errors_name_the_file_and_the_line(layout, line, message):
    path = layout / "labels" / "train" / "img0.txt"
    path.write_text(line + "\n")
    (layout / "masks" / "train" / "img0_object.png").unlink()
    with pytest.raises(DatasetError) as e:
        read_split(layout, "train")
    assert str(e.value) == f"{path.parent}/{message}"


def test_yolo_data_yaml_must_have_the_skeletons_shape_and_classes(layout):
    from appliance.lab.labels_io import read_yolo

    (layout / "data.yaml").write_text("kpt_shape: [17, 3]\nnames: [person]\n")
    with pytest.raises(DatasetError, match=r"data.yaml: kpt_shape \[17, 3\], the skeleton needs \[4, 3\]"):
        read_yolo(layout)
    (layout / "data.yaml").write_text("kpt_shape: [4, 3]\nnames:\n  0: person\n  1: bean\n")
    with pytest.raises(DatasetError, match=r"names \['person', 'bean'\], the appliance's classes are 0 grasper, 1 bean"):
        read_yolo(layout)


def test_import_refuses_to_overwrite_an_image_already_there(layout, tmp_path):
    export_dataset(layout, "train", "coco", tmp_path / "out")
    import_dataset("coco", tmp_path / "out", tmp_path / "back", copies=0)
    with pytest.raises(DatasetError, match=r"img0.jpg is already in split 'train'; import into another folder or "
                                           r"split, or pass --overwrite"):
        import_dataset("coco", tmp_path / "out", tmp_path / "back", copies=0)
    import_dataset("coco", tmp_path / "out", tmp_path / "back", copies=0, overwrite=True)


def test_jaws_are_named_as_the_dataset_names_them(tmp_path):
    it = _items(tmp_path)[0]
    g = it.labels[0]
    swapped = Label(GRASPER, g.box, g.keypoints[[1, 0, 2, 3]], g.mask, "x")
    again = check(LabelledImage(it.name, it.path, W, H, (swapped, it.labels[1]), it.marker, "t"))
    np.testing.assert_array_equal(again.labels[0].keypoints, g.keypoints)


def test_cvat_file_is_xml_cvat_reads(layout, tmp_path):
    export_dataset(layout, "train", "cvat", tmp_path / "out")
    root = ET.parse(tmp_path / "out" / "annotations.xml").getroot()
    assert root.find("version").text == "1.1"
    sk = root.find("image").find("skeleton")
    assert [p.get("label") for p in sk] == ["jaw_a", "jaw_b", "wrist", "shaft"]
    assert [p.get("occluded") for p in sk] == ["0", "1", "0", "0"]
