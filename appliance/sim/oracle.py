"""A ground-truth "oracle" detector: the simulator's exact keypoints as detections.

Stands in for the pose model where a test or benchmark must not depend on it,
and bounds what the rest of the pipeline can do. It behaves like the model in
the ways that matter downstream: jaw tips come unordered (randomly swapped per
view), keypoints outside the image have zero confidence, occluded ones lower
confidence, and optional Gaussian pixel noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.fake import clip_frame

from appliance.sim import OCCLUDED, VISIBLE, GroundTruth
from appliance.sim.clip import Clip


@dataclass(frozen=True)
class OracleDetection:
    cls: int
    score: float
    box: np.ndarray        # (4,) x0 y0 x1 y1 px
    keypoints: np.ndarray  # (4, 2) px
    kpt_conf: np.ndarray   # (4,)
    head_peak: float = float("nan")  # as detect.Detection: no head model placed these


class OracleDetector:
    provider = "oracle"

    def __init__(self, noise_px: float = 0.0, seed: int = 0, occluded_conf: float = 0.5):
        self.noise_px = noise_px
        self.rng = np.random.default_rng(seed)
        self.occluded_conf = occluded_conf

    def detect_truth(self, truth: GroundTruth, present: list[bool] | None = None) -> list[list[OracleDetection]]:
        V = truth.keypoints_2d.shape[0]
        out = []
        for v in range(V):
            dets = []
            if present is not None and not present[v]:
                out.append(dets)
                continue
            for t in range(truth.keypoints_2d.shape[1]):
                vis = truth.visibility[v, t]
                if (vis == VISIBLE).sum() < 2:
                    continue
                kp = truth.keypoints_2d[v, t] + self.rng.normal(0, self.noise_px, (4, 2)) * (self.noise_px > 0)
                conf = np.where(vis == VISIBLE, 0.95, np.where(vis == OCCLUDED, self.occluded_conf, 0.0))
                if self.rng.random() < 0.5:
                    kp, conf = kp[[1, 0, 2, 3]], conf[[1, 0, 2, 3]]
                seen = kp[conf > 0]
                box = np.array([*seen.min(axis=0) - 4, *seen.max(axis=0) + 4])
                dets.append(OracleDetection(0, 0.9, box, kp, conf))
            for b in range(truth.beans_2d.shape[1]):
                if truth.bean_visibility[v, b] != VISIBLE:
                    continue
                c = truth.beans_2d[v, b] + self.rng.normal(0, self.noise_px, 2) * (self.noise_px > 0)
                dets.append(OracleDetection(1, 0.9, np.array([*c - 6, *c + 6]), np.tile(c, (4, 1)),
                                            np.full(4, 0.95)))
            out.append(dets)
        return out


class OracleStage:
    """The oracle detector bound to a fake clip: frame set n -> the truth of the clip frame the
    fake array shows for it (``drivers.fake.clip_frame``)."""

    provider = "oracle"

    def __init__(self, clip: Clip, noise_px: float = 0.0, seed: int = 0, bounce: bool = True):
        self.clip = clip
        self.bounce = bounce            # as the fake array replays it (source.fake.replay)
        self.oracle = OracleDetector(noise_px, seed)

    def read(self, fs) -> list:
        return fs.images()

    def detect_frameset(self, fs) -> list[list]:
        truth = self.clip.truths[clip_frame(fs.sequence, len(self.clip.truths), self.bounce)]
        return self.oracle.detect_truth(truth, [f is not None for f in fs.frames])

    def observe(self, rec) -> None:
        """The oracle needs no guidance."""

    def counters(self) -> dict[str, int]:
        return {}
