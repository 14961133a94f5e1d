"""`appliance eval reconstruction` on the simulator: the shape of Table I, exact numbers for
exact detections, the perturbed rig, and the published-pose rows."""
import math

import numpy as np

import pytest

from appliance.config import Reconstruct
from appliance.lab.eval_reconstruction import evaluate, format_table


@pytest.fixture(scope="module")
def exact():
    return evaluate(None, frames=6, detector="oracle", noise_px=0.0, perturb_deg=0.0, perturb_mm=0.0,
                    threshold_px=8.0, progress=lambda *a: None)


def test_every_view_count_and_combination(exact):
    assert sorted(exact["per_views"]) == list(range(2, 11))
    for k, row in exact["per_views"].items():
        assert row["combinations"] == math.comb(10, k)
    assert exact["tool_instances"] >= 5 and exact["bean_instances"] >= 15


def test_exact_detections_give_exact_geometry(exact):
    for row in list(exact["per_views"].values()) + [exact["one_array_5_views"]]:
        assert row["BPE_PD"] < 1e-6
        assert row["wrist_median"] < 1e-6 and row["jaw_median"] < 1e-6 and row["bean_median"] < 1e-6
        assert row["shaft_deg_median"] < 1e-4 and row["shaft_port_deg_median"] < 1e-4
    for name, pub in exact["published"].items():
        # a new tool is published from its confirm_sets-th frame set on (of the 6); the One-Euro
        # filter lags a moving tool by a little; nothing else is off
        assert pub["tool_poses"] >= 6 - (Reconstruct().confirm_sets - 1), name
        assert pub["wrist_median"] < 2.0 and pub["shaft_deg_median"] < 1.0, (name, pub)
    text = format_table(exact)
    assert text.splitlines()[0].startswith("Reconstruction on the simulator: oracle (noise 0.0 px)")
    assert "one_array_5_views" in text and "all_views" in text


def test_a_perturbed_rig_shows_in_the_numbers():
    r = evaluate(None, frames=6, detector="oracle", noise_px=0.0, perturb_deg=0.2, perturb_mm=0.3,
                 threshold_px=8.0, progress=lambda *a: None)
    five = r["one_array_5_views"]
    assert 0.2 < five["BPE_PD"] < 5.0
    assert 0.05 < five["wrist_median"] < 3.0
    assert r["perturbation"] == {"rot_deg": 0.2, "trans_mm": 0.3}


def test_published_poses_with_unknown_jaws_are_counted_not_scored():
    from types import SimpleNamespace

    from appliance.lab.eval_reconstruction import pose_errors, pose_medians, score_poses

    g = np.array([[10.0, 0, 0], [-10.0, 0, 0], [0, 0, 20], [0, 0, 50]])
    truth = SimpleNamespace(keypoints_3d=g[None], shaft_axis=np.array([[0.0, 0, 1]]), opening_deg=np.array([30.0]))

    def tool(k):
        return SimpleNamespace(keypoints_mm=k, held=False, shaft_dir=np.array([0.0, 0, 1]), jaw_angle_deg=31.0)

    known = g + [0.0, 0, 1]                  # 1 mm off everywhere
    unknown = known.copy()
    unknown[:2] = np.nan                      # published with jaws null
    err = pose_errors()
    score_poses(SimpleNamespace(tools=[tool(known), tool(unknown)]), truth, err)
    m = pose_medians(err)
    assert m["tool_poses"] == 2 and m["jaws_unknown"] == 1
    assert m["wrist_median"] == pytest.approx(1.0) and m["jaw_median"] == pytest.approx(1.0)
