"""The keypoint branch widening of ``appliance train --kpt-channels``.

Needs the training extra: ``.venv-train/bin/python -m pytest tests/test_train.py``
(skipped in the runtime venv). A randomly initialised model at our scale, widened,
predicts exactly what it did; the exported ONNX carries the width.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("ultralytics")

from appliance.lab.train import _offline_env, model_yaml, widen_checkpoint  # noqa: E402


def test_widened_keypoint_branch_predicts_what_the_narrow_one_did(tmp_path: Path):
    _offline_env(tmp_path)
    from ultralytics.nn.modules import head
    from ultralytics.nn.tasks import PoseModel

    narrow = PoseModel(str(model_yaml(tmp_path, "t")), nc=2, data_kpt_shape=(4, 3), verbose=False)
    if hasattr(head.Pose, "_easyvis_stock_init"):      # another test in this process widened Pose
        pytest.skip("Pose is already widened in this process")
    narrow.names = {0: "grasper", 1: "bean"}
    for m in narrow.modules():                            # BN statistics that are not the defaults
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    torch.save({"model": narrow, "train_args": {}, "epoch": -1}, tmp_path / "narrow.pt")
    try:
        widen_checkpoint(tmp_path / "narrow.pt", tmp_path / "wide.pt", 32)
        wide = torch.load(tmp_path / "wide.pt", map_location="cpu", weights_only=False)["model"]
    finally:
        head.Pose.__init__ = head.Pose._easyvis_stock_init   # later models in this process: stock
        del head.Pose._easyvis_stock_init
    assert [b[0].conv.out_channels for b in narrow.model[-1].cv4] == [12, 12, 12]
    assert [b[0].conv.out_channels for b in wide.model[-1].cv4] == [32, 32, 32]
    x = torch.rand(2, 3, 224, 288)
    with torch.no_grad():
        a, b = narrow.eval()(x)[0], wide.eval()(x)[0]
    assert a.shape == b.shape == (2, 4 + 2 + 12, 28 * 36 + 14 * 18 + 7 * 9)
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=0, atol=1e-4)
    assert sum(p.numel() for p in wide.parameters()) > sum(p.numel() for p in narrow.parameters())
