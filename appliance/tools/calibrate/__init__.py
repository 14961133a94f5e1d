"""Calibrating the trocar arrays from views of a ChArUco board.

frames (sources) -> corners per camera and frame set (observations) ->
intrinsics per camera (intrinsics) -> poses in one world frame, bundle-adjusted
(extrinsics) -> rig TOML + report (report). ``calibrate`` runs the chain on
observations; ``appliance calibrate`` (cli) runs it on a folder of videos.
"""
from __future__ import annotations

from dataclasses import dataclass


from appliance.errors import CalibrationError
from appliance.geometry.rig import Rig
from appliance.tools.calibrate.board import BoardDetector, Detection, load_board, write_png
from appliance.tools.calibrate.extrinsics import Extrinsics, calibrate_extrinsics
from appliance.tools.calibrate.intrinsics import Intrinsics, calibrate_intrinsics
from appliance.tools.calibrate.observations import Observations, check, collect
from appliance.tools.calibrate.report import Report, make_report
from appliance.tools.calibrate.sources import FrameSource, open_source


@dataclass
class Calibration:
    rig: Rig
    report: Report
    extrinsics: Extrinsics
    intrinsics: list[Intrinsics] | None     # None when the intrinsics were given


def calibrate(obs: Observations, detector: BoardDetector, given: Rig | None = None,
              reference: str | None = None, origin_sync: int | None = None,
              refine_intrinsics: bool = False) -> Calibration:
    """The rig from board observations.

    given: a rig whose cameras' intrinsics (K, dist) are used as they are; None =
    calibrate them here. refine_intrinsics: also adjust all 9 of each camera in the
    bundle adjustment (off by default: on a hand-held recording with unsynchronised
    cameras it fits the motion between exposures, see the tests). reference: the camera whose
    board view sets the world frame (default the first); origin_sync: the frame
    set whose board lies on the floor (default the reference camera's first good view).
    """
    warnings = check(obs, f"the {detector.board.columns} x {detector.board.rows} board")
    names = obs.names
    ref = 0 if reference is None else _index(names, reference)
    intr = None
    if given is not None:
        K, dist = [], []
        for v, n in enumerate(names):
            if n not in given.names:
                raise CalibrationError(f"camera {n}: not in the given intrinsics (it has "
                                       f"{given.names}); rename the video or calibrate "
                                       f"without --intrinsics")
            c = given[n]
            if tuple(c.size) != tuple(obs.sizes[v]):
                w, h = obs.sizes[v]
                raise CalibrationError(f"camera {n}: the given intrinsics are for "
                                       f"{c.size[0]}x{c.size[1]} but its video is {w}x{h}; record at "
                                       f"the calibrated size or calibrate without --intrinsics")
            K.append(c.K)
            dist.append(c.dist)
    else:
        intr = [calibrate_intrinsics(obs.uv[v], detector.object_points, obs.sizes[v], n)
                for v, n in enumerate(names)]
        K, dist = [i.K for i in intr], [i.dist for i in intr]
    ext = calibrate_extrinsics(obs, K, dist, detector.object_points, reference=ref,
                               origin_sync=origin_sync, refine_intrinsics=refine_intrinsics)
    ext.warnings[:0] = warnings
    report = make_report(obs, ext, detector.board.square_mm, detector.board.corners_shape, intr)
    return Calibration(ext.rig, report, ext, intr)


def _index(names: tuple[str, ...], name: str) -> int:
    if name not in names:
        raise CalibrationError(f"reference camera {name!r} is not one of {list(names)}")
    return names.index(name)


__all__ = ["BoardDetector", "Calibration", "Detection", "Extrinsics", "FrameSource", "Intrinsics",
           "Observations", "Report", "calibrate", "calibrate_extrinsics", "calibrate_intrinsics",
           "check", "collect", "load_board", "make_report", "open_source", "write_png"]
