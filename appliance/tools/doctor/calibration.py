"""The calibration checks: is there a rig that matches the cameras (names, order, image size),
how old it is, and the reprojection error of the current detections through it (a camera that
moved since calibration shows up there).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from appliance.config import ApplianceConfig
from appliance.tools.doctor.checks import BPE_FAIL_PX, BPE_WARN_PX, FAIL, PASS, SKIP, WARN, Capture, Check


def _calibration(cfg: ApplianceConfig, infos: list, cap: Capture | None):
    """(checks, rig or None): present, matching the cameras, its age."""
    from appliance.errors import CalibrationError
    from appliance.geometry.rig import load_rig
    from appliance.pipeline.build import build_rig

    file = cfg.calibration.file
    recal = "run `appliance calibrate` and point calibration.file at the rig TOML"
    if not file and cfg.source.type == "v4l2":
        return [Check("calibration", FAIL, "calibration.file is empty: the simulator's rig does not "
                      "describe real cameras", recal),
                Check("calibration.age", SKIP, "no calibration")], None
    path = cfg.resolve(file) if file else None
    try:
        rig = load_rig(path) if path else build_rig(cfg)
    except CalibrationError as exc:
        return [Check("calibration", FAIL, str(exc), recal),
                Check("calibration.age", SKIP, "no calibration")], None
    where = str(path) if path else "the simulator's exact rig (calibration.file empty)"
    checks = []
    names = [c.name for c in infos]
    sizes = {c.name: (c.width, c.height) for c in infos}
    for fs in (cap.samples if cap else []):     # what the frames really are beats what the source says
        for f in fs.frames:
            if f is not None:
                sizes[f.camera] = (f.image.shape[1], f.image.shape[0])
    data = {"file": str(path) if path else "", "cameras": rig.names}
    if not infos:
        checks.append(Check("calibration", WARN, f"{where}: {len(rig)} cameras; no cameras to compare",
                            "fix the cameras first", data))
    elif set(rig.names) != set(names):
        checks.append(Check("calibration", FAIL, f"{where} has cameras {rig.names}, the source has {names}",
                            "calibrate these cameras with `appliance calibrate`, or name the cameras in "
                            "the config as in the rig", data))
    elif rig.names != names:
        checks.append(Check("calibration", FAIL, f"{where} lists the cameras in another order "
                            f"({rig.names}) than the source ({names})",
                            "list the cameras in the config in the rig's order", data))
    else:
        wrong = [f"{n} is {sizes[n][0]}x{sizes[n][1]}, calibrated at {rig[n].size[0]}x{rig[n].size[1]}"
                 for n in names if tuple(sizes[n]) != tuple(rig[n].size)]
        if wrong:
            checks.append(Check("calibration", FAIL, f"{where}: " + "; ".join(wrong),
                                "set the capture size to the calibrated one, or calibrate at this size",
                                data))
        else:
            checks.append(Check("calibration", PASS, f"{where}: {len(rig)} cameras match "
                                f"({names[0]}...{names[-1]}, {sizes[names[0]][0]}x{sizes[names[0]][1]})",
                                data=data))
    checks.append(_age(cfg, path))
    return checks, (rig if checks[0].status == PASS else None)


def _age(cfg: ApplianceConfig, path: Path | None) -> Check:
    if path is None:
        return Check("calibration.age", PASS, "the simulator's rig does not age")
    days = (time.time() - path.stat().st_mtime) / 86400
    limit = cfg.calibration.max_age_days
    data = {"days": round(days, 1), "max_age_days": limit}
    if days > limit:
        return Check("calibration.age", WARN, f"calibrated {days:.0f} days ago (file date), more than "
                     f"calibration.max_age_days = {limit:g}",
                     "recalibrate with `appliance calibrate` (or check it: the BPE line)", data)
    return Check("calibration.age", PASS, f"{days:.0f} days old (limit {limit:g})", data=data)


MIN_BEAN_OBSERVATIONS = 10     # bean views in the sampled frame sets, to judge the rig by beans


class SampleDetections:
    """The detect stage over the captured frame sets, run once for the checks that need it
    (a check that crashes in it still fails only its own line)."""

    def __init__(self, stage, cap: Capture | None):
        self.stage, self.cap = stage, cap
        self._dets: list | None = None

    def __call__(self) -> list:
        if self._dets is None:
            self._dets = [self.stage.detect_frameset(fs) for fs in self.cap.samples]
        return self._dets


def _bpe(cfg: ApplianceConfig, rig, stage, note: str, cap: Capture | None,
         detections: SampleDetections) -> Check:
    """The reprojection error of the current detections: a moved camera shows up here.

    Measured with every associated view kept (no rejection, a wide association
    gate): the pipeline's robust triangulation drops a view that disagrees by
    more than reject_threshold_px, which hides a drifted rig behind a low BPE
    and objects split in two. The pipeline's own figure is in the detail.

    The beans' centres are the probe when there are enough of them: a model finds
    them to about a pixel, while its grasper keypoints are several pixels off, which
    would read as a drifted rig on a perfect one. Without beans every point counts.
    """
    from appliance.reconstruct.reconstructor import Reconstructor

    if rig is None:
        return Check("calibration.bpe", SKIP, "no usable calibration")
    if stage is None:
        return Check("calibration.bpe", SKIP, f"no detector: {note}")
    if cap is None or not cap.samples:
        return Check("calibration.bpe", SKIP, "no frames")
    r = cfg.reconstruct
    # every associated view kept, and a wide gate: a rig drifted by a few degrees no longer
    # meets within the pipeline's (2 deg / 5 mm: 5.7 px there, 13.6 px here)
    strict = Reconstructor(rig, reject_threshold_px=1e6, min_views=r.min_views,
                           association_threshold_px=4 * r.association_threshold_px,
                           kpt_conf_threshold=cfg.detector.kpt_conf_threshold)
    live = Reconstructor.from_config(rig, cfg)
    total = n = live_total = live_n = found = 0
    beans: list[tuple[float, int]] = []             # (BPE, views) per bean
    for dets in detections():
        found += sum(len(d or []) for d in dets)
        a, b = strict(dets), live(dets)
        if a.bpe_count:
            total, n = total + a.bpe_px * a.bpe_count, n + a.bpe_count
        beans += [(float(x.bpe_px), int(x.used.sum())) for x in a.beans if np.isfinite(x.bpe_px)]
        if b.bpe_count:
            live_total, live_n = live_total + b.bpe_px * b.bpe_count, live_n + b.bpe_count
    bean_n = sum(k for _, k in beans)
    by = f" ({note})" if note else ""
    if not n:
        return Check("calibration.bpe", WARN, f"nothing reconstructed in {len(cap.samples)} frame sets "
                     f"({found} detections){by}",
                     "put a grasper or beans where two cameras see them and run again")
    probe, bpe = "all points", total / n
    if bean_n >= MIN_BEAN_OBSERVATIONS:
        # the median over the beans' views: the wide gate groups a few neighbouring beans wrongly
        # (a cup holds several), which a mean would read as drift
        err = np.repeat([e for e, _ in beans], [k for _, k in beans])
        n, probe, bpe = bean_n, "bean centres, median", float(np.median(err))
    data = {"bpe_px": round(bpe, 3), "observations": n, "probe": probe,
            "pipeline_bpe_px": round(live_total / live_n, 3) if live_n else None}
    detail = (f"{bpe:.1f} px reprojection error over {n} observations ({probe}) in {len(cap.samples)} frame "
              f"sets{by}; the pipeline, dropping views over {r.reject_threshold_px:g} px, would report "
              f"{live_total / live_n if live_n else float('nan'):.1f} px")
    if bpe > BPE_FAIL_PX:
        return Check("calibration.bpe", FAIL, f"drifted rig: {detail}",
                     "recalibrate with `appliance calibrate` (a camera moved since calibration)", data)
    if bpe > BPE_WARN_PX:
        return Check("calibration.bpe", WARN, detail,
                     "recalibrate soon with `appliance calibrate` (the rig is drifting)", data)
    return Check("calibration.bpe", PASS, detail, data=data)


def _ports(cfg: ApplianceConfig, rig, stage, cap: Capture | None, detections: SampleDetections) -> Check:
    """Do the tools seen now go through the configured trocar ports? A port list that is wrong
    (a box rebuilt, a typo, another rig frame) leaves every tool on eq. 1-2 alone, silently."""
    from appliance.reconstruct.reconstructor import Reconstructor

    r = cfg.reconstruct
    if not r.ports:
        return Check("calibration.ports", SKIP, "no [reconstruct] ports listed: the shaft direction comes "
                     "from eq. 1-2 alone")
    if rig is None or stage is None or cap is None or not cap.samples:
        return Check("calibration.ports", SKIP, "no usable calibration, detector or frames")
    rec = Reconstructor.from_config(rig, cfg)
    used = [0] * len(r.ports)
    poses = 0
    for dets in detections():
        for t in rec(dets).tools:
            if not np.isfinite(t.shaft_dir).all():
                continue
            poses += 1
            if np.isfinite(t.port_mm).all():
                used[int(np.argmin(np.linalg.norm(np.asarray(r.ports) - t.port_mm, axis=1)))] += 1
    data = {"ports": [list(p) for p in r.ports], "tool_poses": poses, "through_port": used}
    if not poses:
        return Check("calibration.ports", SKIP, f"no grasper with a shaft direction in {len(cap.samples)} "
                     "frame sets", data=data)
    detail = (f"{sum(used)} of {poses} tool poses through a listed port (within {r.port_max_deg:g} deg): "
              + ", ".join(f"port {i + 1} {n}" for i, n in enumerate(used)))
    if not sum(used):
        return Check("calibration.ports", WARN, detail,
                     "measure the ports (mm, in the rig's frame) and list them under [reconstruct] ports, "
                     "or empty the list", data)
    return Check("calibration.ports", PASS, detail, data=data)
