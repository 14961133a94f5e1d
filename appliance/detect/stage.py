"""The detect stage as the pipeline sees it: one small protocol, and the plain one (the model on every view)."""
from __future__ import annotations

from typing import Protocol

from appliance.detect.model import Detection, Detector


class DetectStage(Protocol):
    """What the loop calls, in order, on each frame set (``fs``: a drivers.source.FrameSet)."""

    provider: str            # the execution provider that runs ("oracle" for the ground truth)

    def read(self, fs) -> list:
        """Decode the views this frame set's passes will read (None for the others)."""

    def detect_frameset(self, fs) -> list[list[Detection]]:
        """V lists of detections, one per view."""

    def observe(self, rec) -> None:
        """After tracking: ``rec`` (its ``tools``, each with ``keypoints_mm`` (K, 3) and
        ``shaft_dir`` (3,)) says where to look next."""

    def counters(self) -> dict[str, int]:
        """Passes run so far by kind (``full``, ``windows``, ...): the stats' detector_passes."""


def model_counters(detector: Detector, passes: dict[str, int]) -> dict[str, int]:
    """``passes`` plus the graspers the head model re-read, if the detector has one."""
    if detector.head is not None:
        passes = {**passes, "head_refined": detector.head_refined}
    return passes


class ModelStage:
    """The ONNX pose model on the images of a frame set."""

    def __init__(self, detector: Detector):
        self.detector = detector
        self.provider = detector.provider
        self.full_passes = 0

    def read(self, fs) -> list:
        """Every view, decoded."""
        return fs.images()

    def detect_frameset(self, fs) -> list[list]:
        self.full_passes += 1
        return self.detector.detect(fs.images())

    def observe(self, rec) -> None:
        """Every frame set is a full one: nothing to learn from the last."""

    def counters(self) -> dict[str, int]:
        return model_counters(self.detector, {"full": self.full_passes})
