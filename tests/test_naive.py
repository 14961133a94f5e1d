"""The straightforward baseline of `bench pipeline --naive` is a working pipeline: its poses are
scored against the truth like the product's, so the ratio compares like with like."""
import numpy as np

from appliance.config import parse_config
from appliance.lab.eval_reconstruction import pose_errors, pose_medians, score_poses
from appliance.lab.naive import naive_config, run_naive
from appliance.sim.clip import render_clip
from drivers.fake import clip_frame


def test_naive_runs_every_view_every_frame_set_and_its_poses_match_the_truth():
    cfg = parse_config({"detector": {"type": "oracle", "full_every": 8, "staggered": True},
                        "source": {"fake": {"clip_frames": 20, "fps": 20}}, "pipeline": {"warmup_frames": 2}})
    assert naive_config(cfg).detector.full_every == 1 and not naive_config(cfg).detector.staggered
    clip = render_clip(cfg)
    err, seqs = pose_errors(), []

    def scored(fs, rec):
        seqs.append(fs.sequence)
        score_poses(rec, clip.truths[clip_frame(fs.sequence, len(clip.truths), True)], err)

    r = run_naive(cfg, 1.5, clip, on_processed=scored)
    assert r["frames_processed"] == len(seqs) >= 15          # 20 fps offered for 1.5 s
    assert np.isfinite(r["latency_ms"]["median_ms"]) and r["latency_ms"]["median_ms"] > 0
    a = pose_medians(err)
    assert a["tool_poses"] >= 10 and a["wrist_median"] < 1.0, a
