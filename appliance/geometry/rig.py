"""Calibrated cameras and camera rigs (world units: millimetres).

A ``Camera`` holds intrinsics K (3x3), OpenCV distortion (k1 k2 p1 p2 k3) and the
world-to-camera pose (x_cam = R @ x_world + t). A ``Rig`` is an ordered group of
cameras with the operations of the paper: projection, triangulation, BPE.
The rig file is one TOML a person can read and diff (``save_rig``/``load_rig``);
anipose's ``calibration.toml`` and caliscope's ``config.toml`` /
``camera_array.toml`` import through ``load_rig`` too.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from appliance.errors import CalibrationError, GeometryError
from appliance.tomlfile import read_toml, write_toml


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera. size = (width, height) in pixels."""

    name: str
    size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        where = f"camera {self.name!r}"
        K = _array(self.K, (3, 3), f"{where}: K")
        dist = np.zeros(5)
        d = np.asarray(self.dist, dtype=float).ravel()
        if d.size not in (0, 4, 5) or not np.all(np.isfinite(d)):
            raise CalibrationError(f"{where}: distortion must be 4 or 5 finite numbers "
                                   f"(k1 k2 p1 p2 [k3]), got {d.size}")
        dist[: d.size] = d
        R = _array(self.R, (3, 3), f"{where}: R")
        t = _array(self.t, (3,), f"{where}: t")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CalibrationError(
                f"{where}: R is not a rotation matrix (R @ R.T != I or det(R) = "
                f"{np.linalg.det(R):.4f}); store the world-to-camera rotation, "
                f"not a Rodrigues vector or a scaled matrix")
        if abs(np.linalg.det(K)) < 1e-9 or K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1:
            raise CalibrationError(
                f"{where}: K is singular or not an intrinsic matrix "
                f"(need fx > 0, fy > 0, K[2] = [0, 0, 1]), got {K.tolist()}")
        w, h = (int(v) for v in self.size)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"{where}: size must be [width, height] > 0, got {self.size}")
        for k, v in (("K", K), ("dist", dist), ("R", R), ("t", t), ("size", (w, h))):
            object.__setattr__(self, k, v)
        for arr in (K, dist, R, t):
            arr.setflags(write=False)
        object.__setattr__(self, "_ray_matrix", np.linalg.inv(K).T @ R)   # pixel [u v 1] -> world ray

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix K [R | t] (for undistorted pixels)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def center(self) -> np.ndarray:
        """(3,) optical centre in world coordinates."""
        return -self.R.T @ self.t

    def project(self, X: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> distorted pixels (N, 2); NaN behind the camera."""
        X = np.asarray(X, dtype=float).reshape(-1, 3)
        return _to_pixels(X @ self.R.T + self.t, self.K, self.dist)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> ideal (undistorted) pixels (N, 2); NaN stays NaN."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        if not self.dist.any():
            return uv.copy()
        out = np.full_like(uv, np.nan)
        ok = np.all(np.isfinite(uv), axis=1)
        if ok.any():
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
            und = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), self.K, self.dist,
                                      R=None, P=self.K, criteria=crit)
            out[ok] = und.reshape(-1, 2)
        return out

    def ray(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> unit viewing rays in world coordinates (N, 3)."""
        und = self.undistort(uv)
        d = np.hstack([und, np.ones((len(und), 1))]) @ self._ray_matrix  # R.T K^-1 [u v 1] per row
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def with_pose(self, R: np.ndarray, t: np.ndarray) -> "Camera":
        return Camera(self.name, self.size, self.K, self.dist, R, t)


def _to_pixels(Xc: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., N, 3) -> distorted pixels (..., N, 2) through K (..., 3, 3) and
    OpenCV's k1 k2 p1 p2 k3 (..., 5); NaN behind the camera. One camera, or a rig's V at once."""
    z = Xc[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y = Xc[..., 0] / z, Xc[..., 1] / z
    k1, k2, p1, p2, k3 = (dist[..., i, None] for i in range(5))
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.stack([K[..., 0, 0, None] * xd + K[..., 0, 1, None] * yd + K[..., 0, 2, None],
                   K[..., 1, 1, None] * yd + K[..., 1, 2, None]], axis=-1)
    uv[z <= 0] = np.nan
    return uv


def _array(value, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{where}: not a numeric array ({exc})") from None
    if arr.shape != shape:
        raise CalibrationError(f"{where}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: contains NaN or infinity")
    return arr


class Rig:
    """An ordered group of cameras (the views V of every array in this module)."""

    def __init__(self, cameras: Iterable[Camera]):
        self.cameras: tuple[Camera, ...] = tuple(cameras)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise CalibrationError(f"rig: duplicate camera names {names}")
        if not self.cameras:
            raise CalibrationError("rig: no cameras")
        self.P = np.stack([c.P for c in self.cameras])  # (V, 3, 4)
        # stacked for project(): all views in one pass of _to_pixels
        self._R = np.stack([c.R for c in self.cameras])       # (V, 3, 3)
        self._t = np.stack([c.t for c in self.cameras])       # (V, 3)
        self._K = np.stack([c.K for c in self.cameras])       # (V, 3, 3)
        self._dist = np.stack([c.dist for c in self.cameras])  # (V, 5)

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, key: int | str) -> Camera:
        if isinstance(key, str):
            return self.cameras[self.index(key)]
        return self.cameras[key]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise CalibrationError(
                f"rig: no camera named {name!r}; the rig has {self.names}") from None

    def subset(self, names: Sequence[str]) -> "Rig":
        return Rig(self[n] for n in names)

    @property
    def centers(self) -> np.ndarray:
        """(V, 3) optical centres, world mm."""
        return np.stack([c.center for c in self.cameras])

    def check_views(self, uv: np.ndarray, what: str = "points") -> np.ndarray:
        """Validate a (V, N, 2) array of pixel observations against this rig."""
        uv = np.asarray(uv, dtype=float)
        if uv.ndim == 2 and uv.shape[-1] == 2:
            uv = uv[:, None, :]
        if uv.ndim != 3 or uv.shape[-1] != 2:
            raise GeometryError(f"{what}: expected shape (V, N, 2) = views x points x xy, "
                                f"got {uv.shape}")
        if uv.shape[0] != len(self):
            raise GeometryError(f"{what}: {uv.shape[0]} views given but the rig has "
                                f"{len(self)} cameras {self.names}")
        return uv

    def project(self, X: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> distorted pixels (V, N, 2)."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != 3:
            raise GeometryError(f"3D points: expected shape (N, 3), got {X.shape}")
        return _to_pixels(np.einsum("vij,nj->vni", self._R, X) + self._t[:, None], self._K, self._dist)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """(V, N, 2) distorted -> ideal pixels (V, N, 2)."""
        uv = self.check_views(uv)
        return np.stack([c.undistort(p) for c, p in zip(self.cameras, uv)])

    def triangulate(self, uv: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """Distorted pixels (V, N, 2), NaN = unseen -> world points (N, 3) by DLT."""
        from appliance.geometry.triangulate import dlt

        return dlt(self.P, self.undistort(uv), weights)

    def two_views_meet(self, found: Sequence[tuple[int, np.ndarray]], max_px: float) -> bool:
        """Whether two views of ``found`` (view, (n, 2) distorted px) see one point: a pair of
        their points, one from each view, that triangulates to within ``max_px`` of both."""
        from appliance.geometry.triangulate import dlt, project

        V = len(self)
        for (a, uva), (b, uvb) in itertools.combinations(found, 2):
            ia, ib = np.meshgrid(np.arange(len(uva)), np.arange(len(uvb)), indexing="ij")
            uv = np.full((V, ia.size, 2), np.nan)
            uv[a], uv[b] = uva[ia.ravel()], uvb[ib.ravel()]
            und = self.undistort(uv)
            X = dlt(self.P, und, iterations=0)
            err = np.linalg.norm(project(self.P, X)[[a, b]] - und[[a, b]], axis=-1).max(axis=0)
            if (err <= max_px).any():
                return True
        return False

    def reprojection_error(self, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(V, N) pixel distance between projections of X (N, 3) and uv (V, N, 2)."""
        uv = self.check_views(uv)
        return np.linalg.norm(self.project(X) - uv, axis=-1)


# ---------------------------------------------------------------- files

def save_rig(rig: Rig, path: str | Path, comment: str = "") -> None:
    """Write the rig TOML (world mm; R, t world-to-camera)."""
    head = ("EasyVis camera rig. World units: millimetres.\n"
            "Per camera: size = [width, height] px; K intrinsics; dist = OpenCV\n"
            "[k1, k2, p1, p2, k3]; R, t world-to-camera (x_cam = R x_world + t).")
    rows = lambda m: [[float(x) for x in r] for r in np.asarray(m)]  # noqa: E731
    cameras = {c.name: {"size": [int(c.size[0]), int(c.size[1])], "K": rows(c.K),
                        "dist": [float(x) for x in np.ravel(c.dist)], "R": rows(c.R),
                        "t": [float(x) for x in np.ravel(c.t)]} for c in rig.cameras}
    write_toml(path, {"units": "mm", "cameras": cameras}, head + ("\n" + comment if comment else ""))


def load_rig(path: str | Path) -> Rig:
    """Read our rig TOML, anipose's calibration.toml or caliscope's config/camera_array.toml."""
    path = Path(path)
    data = read_toml(path, CalibrationError, "calibration file",
                     "; run `appliance calibrate` or point calibration.file at an existing rig TOML")
    try:
        if "cameras" in data and "units" in data:
            return _from_ours(data)
        if "cameras" in data or any(k.startswith("cam_") and "cam_id" in v
                                    for k, v in data.items() if isinstance(v, dict)):
            return _from_caliscope(data)
        if any(isinstance(v, dict) and "matrix" in v and "rotation" in v for v in data.values()):
            return _from_anipose(data)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: missing or malformed key {exc}") from None
    raise CalibrationError(f"{path}: not a rig file we know (expected [cameras.NAME] tables "
                           f"with K, dist, R, t; or an anipose / caliscope calibration)")


def _from_ours(data: dict) -> Rig:
    scale = {"mm": 1.0, "m": 1000.0}.get(data["units"])
    if scale is None:
        raise CalibrationError(f"units: {data['units']!r} not allowed; use \"mm\" or \"m\"")
    cams = []
    for name, c in data["cameras"].items():
        allowed = {"size", "K", "dist", "R", "t"}
        extra = set(c) - allowed
        if extra:
            raise CalibrationError(f"cameras.{name}: unknown key(s) {sorted(extra)}; "
                                   f"allowed: {sorted(allowed)}")
        missing = allowed - set(c)
        if missing:
            raise CalibrationError(f"cameras.{name}: missing key(s) {sorted(missing)}")
        cams.append(Camera(name, tuple(c["size"]), c["K"], c["dist"], c["R"],
                           np.asarray(c["t"], dtype=float) * scale))
    return Rig(cams)


def _from_caliscope(data: dict) -> Rig:
    """caliscope: translation in metres, rotation a 3x3 world-to-camera matrix."""
    table = data.get("cameras") or {k[4:]: v for k, v in data.items()
                                     if k.startswith("cam_") and isinstance(v, dict)}
    cams = []
    for key, c in sorted(table.items(), key=lambda kv: int(kv[1].get("cam_id", 0))):
        if c.get("ignore") or "rotation" not in c or "translation" not in c:
            continue  # caliscope lists cameras it could not pose; they have no extrinsics
        cams.append(Camera(f"cam_{c.get('cam_id', key)}", tuple(c["size"]), c["matrix"],
                           c["distortions"], c["rotation"],
                           np.asarray(c["translation"], dtype=float) * 1000.0))
    return Rig(cams)


def _from_anipose(data: dict) -> Rig:
    """anipose: rotation a Rodrigues vector, units those of its board (we assume mm)."""
    cams = []
    for key, c in data.items():
        if not isinstance(c, dict) or "matrix" not in c:
            continue
        R = np.asarray(c["rotation"], dtype=float)
        if R.shape == (3,):
            R = cv2.Rodrigues(R)[0]
        cams.append(Camera(str(c.get("name", key)), tuple(c["size"]), c["matrix"],
                           c["distortions"], R, c["translation"]))
    return Rig(cams)
