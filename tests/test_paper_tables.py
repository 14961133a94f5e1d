"""The paper's tables beside ours (lab/paper_tables.py)."""
import importlib.util

import pytest

from appliance.lab import paper_tables as pt


def _results():
    return {"models": {
        "M1": {"augment": "none", "fraction": 1.0, "train_images": 100,
               "pose": {v: (0.5, 0.4, 0.45, 0.3) for v in pt.VARIANTS}},
        "M4": {"augment": "both", "fraction": 1.0, "train_images": 100,
               "pose": {v: (0.9, 0.8, 0.85, 0.7) for v in pt.VARIANTS}},
        "M4@0.02": {"augment": "both", "fraction": 0.02, "train_images": 2,
                    "pose": {"S3": (0.61, 0.52, 0.5, 0.43), "S4": (0.62, 0.53, 0.5, 0.44)}}}}


def test_markdown_puts_ours_beside_the_paper():
    text = pt.markdown(_results())
    assert "| M1 | S3 | 0.500 / 0.400 / 0.450 / 0.300 | 0.580 / 0.347 / 0.343 / 0.328 |" in text
    assert "| M4 | S4 | 0.900 / 0.800 / 0.850 / 0.700 | 0.966 / 0.959 / 0.987 / 0.987 |" in text
    assert "| 2% | 2 | 0.610 / 0.520 / 0.430 | 0.882 | 0.620 / 0.530 / 0.440 | 0.890 |" in text
    assert "| 100% | 100 | 0.900 / 0.800 / 0.700 | 0.995 | 0.900 / 0.800 / 0.700 | 0.992 |" in text
    assert "M2" not in text     # a model not trained gets no row


def test_plot_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    path = pt.plot(_results(), tmp_path / "p.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ultralytics") is None, reason="needs the training extra")
def test_a_tiny_plan_runs_end_to_end(tmp_path):
    plan = pt.Plan(out=tmp_path, minutes=0.02, images=16, val_images=8, init="", models=("M1",), fractions=(0.5,))
    r = pt.run(plan, progress=lambda m: None)
    assert set(r["models"]) == {"M1", "M4@0.5"}
    assert set(r["models"]["M1"]["pose"]) == set(pt.VARIANTS) and set(r["models"]["M4@0.5"]["pose"]) == {"S3", "S4"}
    assert r["models"]["M4@0.5"]["train_images"] == 8
    assert (tmp_path / "tables.json").exists()
