"""Training data mixed by ratio (appliance train --data real+synthetic --ratio 1:3)."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from appliance.lab.labels_io import DatasetError, read_data_yaml, write_data_yaml
from appliance.lab.mix import mix, parse


def _dataset(root: Path, n: int) -> Path:
    (root / "images" / "train").mkdir(parents=True)
    (root / "images" / "S4").mkdir(parents=True)
    for i in range(n):
        (root / "images" / "train" / f"{root.name}{i}.jpg").write_bytes(b"")
    write_data_yaml(root)
    return root


def test_shares_follow_the_ratio_repeating_the_small_set(tmp_path):
    real, synth = _dataset(tmp_path / "real", 5), _dataset(tmp_path / "synth", 95)
    out = mix(parse(f"{real}+{synth}", "1:3"), tmp_path / "mix", seed=1)
    lines = (out / "train.txt").read_text().split()
    assert len(lines) == 100
    by = Counter(Path(p).parents[2].name for p in lines)
    assert by == {"real": 25, "synth": 75}
    assert set(Counter(p for p in lines if "/real/" in p).values()) == {5}       # each real image 5 times
    assert len(set(p for p in lines if "/synth/" in p)) == 75                    # 75 distinct synthetic ones
    meta = read_data_yaml(out / "data.yaml")
    assert meta["train"] == str((out / "train.txt").resolve())
    assert meta["val"] == str((real / "images" / "S4").resolve()) and meta["kpt_shape"] == [4, 3]


def test_without_a_ratio_every_image_once(tmp_path):
    a, b = _dataset(tmp_path / "a", 3), _dataset(tmp_path / "b", 4)
    lines = (mix(parse(f"{a}+{b}", None), tmp_path / "mix") / "train.txt").read_text().split()
    assert sorted(Path(p).name for p in lines) == sorted([f"a{i}.jpg" for i in range(3)] + [f"b{i}.jpg" for i in range(4)])


def test_a_ratio_that_does_not_fit_is_an_error():
    with pytest.raises(DatasetError, match=r"--ratio 1:2:3: 3 shares for 2 datasets \(a\+b\)"):
        parse("a+b", "1:2:3")
    with pytest.raises(DatasetError, match=r"--ratio 'x:1': give one number per dataset"):
        parse("a+b", "x:1")


def test_train_mixes_the_datasets_it_is_given(tmp_path, monkeypatch):
    import appliance.cli as cli
    import appliance.lab.train as lab_train

    real, synth = _dataset(tmp_path / "real", 2), _dataset(tmp_path / "synth", 6)
    seen = {}
    monkeypatch.setattr(cli, "training_venv", lambda module: None)
    monkeypatch.setattr(lab_train, "train", lambda data, run, **kw: seen.setdefault("data", data))
    assert cli.main(["train", "--data", f"{real}+{synth}", "--ratio", "1:1", "--run", str(tmp_path / "run")]) == 0
    assert seen["data"] == tmp_path / "run" / "data"
    lines = (seen["data"] / "train.txt").read_text().split()
    assert sum("/real/" in p for p in lines) == sum("/synth/" in p for p in lines) == 4
