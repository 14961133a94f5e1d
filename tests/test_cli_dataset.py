"""`appliance dataset`: one place for every action, the old ones' --help unchanged, import and export
from the command line, and mine over a recorded session."""
from __future__ import annotations

import json
import socket

import pytest

from appliance.cli import build_parser, main

# `appliance dataset ACTION --help` of the four actions before they moved into cli/dataset.py
BEFORE = {
    'synth': "usage: appliance dataset synth [-h] --out OUT [--images IMAGES]\n                               [--val-images VAL_IMAGES] [--seed SEED]\n                               [--augment {none,marker,background,both}]\n\noptions:\n  -h, --help            show this help message and exit\n  --out OUT\n  --images IMAGES\n  --val-images VAL_IMAGES\n  --seed SEED\n  --augment {none,marker,background,both}\n                        substitution on the training images: the paper's M1\n                        (none) to M4 (both, the default); the scenes are the\n                        same for every choice, and S1-S4 too\n",  # + --augment (issue 21)
    'relabel': 'usage: appliance dataset relabel [-h] --src SRC --out OUT\n\noptions:\n  -h, --help  show this help message and exit\n  --src SRC\n  --out OUT\n',
    'crops': 'usage: appliance dataset crops [-h] --data DATA [--images IMAGES] [--size W H]\n                               [--seed SEED]\n\noptions:\n  -h, --help       show this help message and exit\n  --data DATA      dataset folder (its train split gets the crops)\n  --images IMAGES  at most this many crops\n  --size W H       window size (default 320 256)\n  --seed SEED\n',
    'order-jaws': 'usage: appliance dataset order-jaws [-h] --data DATA\n\noptions:\n  -h, --help   show this help message and exit\n  --data DATA\n',
}


@pytest.mark.parametrize("action", sorted(BEFORE))
def test_the_old_actions_help_is_byte_identical(action, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["dataset", action, "--help"])
    assert capsys.readouterr().out == BEFORE[action]


def test_dataset_help_lists_every_action(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["dataset", "--help"])
    out = capsys.readouterr().out
    for action in ("synth", "relabel", "crops", "order-jaws", "import", "export", "mine"):
        assert f"    {action}" in out


def test_import_and_export_from_the_command_line(tmp_path, capsys):
    from tests.test_labels_io import _items
    from appliance.lab.labels_io import write_split

    (tmp_path / "src").mkdir()
    write_split(_items(tmp_path / "src"), tmp_path / "data", "train")
    assert main(["dataset", "export", "--data", str(tmp_path / "data"), "--format", "coco",
                 "--out", str(tmp_path / "coco")]) == 0
    assert "3 images, 4 objects, 1 images with masks" in capsys.readouterr().out
    assert main(["dataset", "import", "--format", "coco", "--src", str(tmp_path / "coco"),
                 "--out", str(tmp_path / "back"), "--copies", "2"]) == 0
    out = capsys.readouterr().out
    assert "imported 3 images into" in out and "2 graspers, 2 beans; 1 with object masks, 1 with marker masks" in out
    assert "2 substituted copies" in out
    doc = json.loads((tmp_path / "coco" / "annotations.json").read_text())
    doc["categories"][0]["keypoints"] = ["jaw_a", "jaw_b", "wrist"]
    (tmp_path / "coco" / "annotations.json").write_text(json.dumps(doc))
    assert main(["dataset", "import", "--format", "coco", "--src", str(tmp_path / "coco"),
                 "--out", str(tmp_path / "bad")]) == 2
    assert "category 'grasper' (id 1) has keypoints ['jaw_a', 'jaw_b', 'wrist']" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_mine_a_recorded_session(tmp_path, capsys):
    from appliance.config import DEFAULT_CONFIG

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    box = tmp_path / "box.toml"
    box.write_text(DEFAULT_CONFIG.read_text().replace("clip_frames = 90", "clip_frames = 20")
                   .replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
                   .replace('"../models/easyvis-pose', f'"{DEFAULT_CONFIG.parents[1] / "models"}/easyvis-pose'))
    assert main(["record", "--config", str(box), "--out", str(tmp_path / "session"), "--frames", "20"]) == 0
    capsys.readouterr()
    assert main(["dataset", "mine", "--recording", str(tmp_path / "session"), "--out", str(tmp_path / "mined"),
                 "--keep", "3"]) == 0
    out = capsys.readouterr().out
    assert "mined" in out and "20 frame sets" in out
    report = json.loads((tmp_path / "mined" / "mine.json").read_text())
    assert report["frame_sets"] == 20 and len(report["kept"]) <= 3
    assert report["written"]["images"] == len(list((tmp_path / "mined" / "images").iterdir()))
    if report["written"]["images"]:
        assert main(["dataset", "import", "--format", "cvat", "--src", str(tmp_path / "mined"),
                     "--out", str(tmp_path / "data"), "--copies", "0"]) == 0
