"""How good a calibration is, in numbers a technician can judge.

Per camera: RMS reprojection error of the bundle adjustment, board views used,
and image coverage (the fraction of an 8 x 6 grid of cells in which a corner was
seen: corners only in the middle leave the distortion at the edges unknown).
For the whole rig: the board triangulated from all cameras, its square edges
against their printed length (a scale check a person understands).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from appliance.geometry.rig import Rig
from appliance.tools.calibrate.extrinsics import Extrinsics
from appliance.tools.calibrate.intrinsics import Intrinsics
from appliance.tools.calibrate.observations import Observations, coverage



@dataclass(frozen=True)
class CameraReport:
    name: str
    rms_px: float                 # bundle adjustment, corners used
    views_used: int               # board views in the adjustment
    coverage: float               # 0..1 of the 8 x 6 image cells with a corner
    intrinsics_rms_px: float | None = None   # cv2.calibrateCamera, when calibrated here
    intrinsics_views: int | None = None


@dataclass(frozen=True)
class Report:
    cameras: list[CameraReport]
    square_mm: float
    edge_mean_mm: float           # mean triangulated square edge
    edge_median_mm: float
    edge_rms_pct: float           # RMS of (edge - square) / square, %
    edge_p95_pct: float           # 95th percentile of |edge - square| / square, %
    edges: int                    # edges measured
    origin_sync: int
    warnings: list[str] = field(default_factory=list)

    def problems(self, max_rms_px: float = 1.5, max_edge_pct: float = 1.0,
                 min_coverage: float = 0.3) -> list[str]:
        """What a technician should fix before trusting the rig (empty = good)."""
        out = []
        for c in self.cameras:
            if c.rms_px > max_rms_px:
                out.append(f"camera {c.name}: reprojection error {c.rms_px:.2f} px > {max_rms_px} px "
                           f"(motion blur, cameras not exposing together while the board moves, "
                           f"a bent board or poor intrinsics)")
            if c.coverage < min_coverage and c.intrinsics_rms_px is not None:
                out.append(f"camera {c.name}: corners cover only {100 * c.coverage:.0f}% of the image; "
                           f"move the board into its corners and edges too")
        scale = abs(self.edge_mean_mm / self.square_mm - 1) * 100 if self.edges else np.inf
        if scale > max_edge_pct:
            out.append(f"triangulated squares measure {self.edge_mean_mm:.3f} mm, printed "
                       f"{self.square_mm:g} mm ({scale:.2f}% off): check square_mm against the print")
        return out

    def text(self) -> str:
        lines = [f"{'camera':<14}{'rms px':>8}{'views':>7}{'cover':>7}{'intr rms':>10}{'intr views':>11}"]
        for c in self.cameras:
            ir = f"{c.intrinsics_rms_px:.3f}" if c.intrinsics_rms_px is not None else "given"
            iv = str(c.intrinsics_views) if c.intrinsics_views is not None else "-"
            lines.append(f"{c.name:<14}{c.rms_px:>8.3f}{c.views_used:>7}{100 * c.coverage:>6.0f}%"
                         f"{ir:>10}{iv:>11}")
        if self.edges:
            off = 100 * (self.edge_mean_mm / self.square_mm - 1)
            lines.append(f"board squares ({self.edges} edges triangulated): mean "
                         f"{self.edge_mean_mm:.3f} mm for {self.square_mm:g} mm ({off:+.2f}%), "
                         f"median {self.edge_median_mm:.3f} mm, RMS {self.edge_rms_pct:.2f}%, "
                         f"95% within {self.edge_p95_pct:.2f}%")
        else:
            lines.append("board squares: no corner seen by two cameras at once; scale unchecked")
        lines.append(f"world frame: the board of frame set {self.origin_sync} (origin at its corner, z up)")
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def board_edges(n_across: int, n_down: int) -> np.ndarray:
    """(E, 2) corner-id pairs one square apart (ids row-major, n_across per row)."""
    ids = np.arange(n_across * n_down).reshape(n_down, n_across)
    return np.concatenate([np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], 1),
                           np.stack([ids[:-1].ravel(), ids[1:].ravel()], 1)])


def triangulated_edges(rig: Rig, uv: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Lengths (mm) of the board edges triangulated from uv (V, F, M, 2); only edges
    with both corners seen by two or more cameras."""
    V, F, M, _ = uv.shape
    X = rig.triangulate(uv.reshape(V, F * M, 2)).reshape(F, M, 3)
    d = np.linalg.norm(X[:, edges[:, 0]] - X[:, edges[:, 1]], axis=-1)   # (F, E)
    return d[np.isfinite(d)]


def make_report(obs: Observations, ext: Extrinsics, square_mm: float, corners_shape: tuple[int, int],
                intrinsics: list[Intrinsics] | None = None) -> Report:
    """The report of one calibration. corners_shape: (across, down) inner corners."""
    cams = []
    for v, name in enumerate(obs.names):
        r = ext.residuals[v]
        rms = float(np.sqrt(np.nanmean(r ** 2))) if np.isfinite(r).any() else float("nan")
        grid = coverage(obs.uv[v], obs.sizes[v])
        intr = intrinsics[v] if intrinsics else None
        cams.append(CameraReport(name, rms, int(ext.used[v].sum()), float((grid > 0).mean()),
                                 intr.rms_px if intr else None, intr.views_used if intr else None))
    uv = np.where(np.isfinite(ext.residuals)[..., None], obs.uv, np.nan)
    lengths = triangulated_edges(ext.rig, uv, board_edges(*corners_shape))
    rel = (lengths - square_mm) / square_mm * 100
    stats = ([lengths.mean(), np.median(lengths), np.sqrt(np.mean(rel ** 2)),
              np.percentile(np.abs(rel), 95)] if len(lengths) else [np.nan] * 4)
    return Report(cams, square_mm, *map(float, stats), int(len(lengths)), ext.origin_sync,
                  list(ext.warnings))
