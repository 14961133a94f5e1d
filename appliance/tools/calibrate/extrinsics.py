"""Camera poses in one world frame: initial poses from shared board sightings along a
spanning tree over the cameras, refined by bundle adjustment over all camera and
board poses (and optionally intrinsics) with a robust loss and a sparse Jacobian.

Poses are 4x4 matrices T_a_b mapping b coordinates to a coordinates. The world
frame is the board lying on the floor in the origin frame set: origin at the
board's outer corner next to corner 0, x along its columns, y = -(board y),
z up out of the board (board frame turned half a turn about x).
"""
from __future__ import annotations

import ctypes
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from appliance.errors import CalibrationError
from appliance.geometry.rig import Camera, Rig
from appliance.tools.calibrate.intrinsics import usable_views
from appliance.tools.calibrate.observations import Observations

FLOOR_FROM_BOARD = np.diag([1.0, -1.0, -1.0, 1.0])   # T_board_world for the floor board
N_INTR = 9                                           # fx fy cx cy k1 k2 p1 p2 k3


@dataclass
class Extrinsics:
    """The calibrated rig and what the bundle adjustment saw.

    board_poses: (F, 4, 4) T_world_board per frame set (NaN where not solved);
    used: (V, F) bool board views in the adjustment; residuals: (V, F, M) px, NaN = unused.
    """

    rig: Rig
    board_poses: np.ndarray
    used: np.ndarray
    residuals: np.ndarray
    origin_sync: int
    warnings: list[str]


def to_T(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def board_poses(obs: Observations, K: list, dist: list, object_points: np.ndarray,
                min_corners: int = 6) -> np.ndarray:
    """(V, F, 4, 4) T_camera_board by planar PnP (IPPE, refined by LM); NaN where unusable."""
    V, F = obs.uv.shape[:2]
    out = np.full((V, F, 4, 4), np.nan)
    for v in range(V):
        ok = usable_views(obs.uv[v], object_points, min_corners)
        for f in np.flatnonzero(ok):
            seen = np.isfinite(obs.uv[v, f, :, 0])
            obj, img = object_points[seen], obs.uv[v, f, seen]
            n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K[v], dist[v], flags=cv2.SOLVEPNP_IPPE)
            if not n:
                continue
            best = int(np.argmin(np.ravel(errs)))   # IPPE's two mirror solutions: keep the better
            r, t = cv2.solvePnPRefineLM(obj, img, K[v], dist[v], rvecs[best], tvecs[best])
            if t[2] > 0:
                out[v, f] = to_T(r, t)
    return out


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """Robust mean of poses: the medoid's inliers (rotation within 3x median angle,
    at least 2 deg) averaged; one flipped PnP solution should not tilt an edge."""
    Rs = np.stack([T[:3, :3] for T in Ts])
    ts = np.stack([T[:3, 3] for T in Ts])
    cos = (np.einsum("aij,bij->ab", Rs, Rs) - 1) / 2
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    med = int(np.argmin(ang.sum(1)))
    d = ang[med]
    inl = d <= max(3 * np.median(d), 2.0)
    U, _, Wt = np.linalg.svd(Rs[inl].mean(0))
    R = U @ np.diag([1, 1, np.linalg.det(U @ Wt)]) @ Wt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.median(ts[inl], 0)
    return T


def spanning_tree(poses: np.ndarray, names: tuple[str, ...], root: int) -> tuple[np.ndarray, list[str]]:
    """(V, 4, 4) T_camera_root for every camera, by a maximum spanning tree over the
    cameras weighted by frame sets shared (Prim's); CalibrationError if not connected."""
    V = len(names)
    have = np.isfinite(poses[:, :, 0, 0])                  # (V, F)
    shared = (have[:, None] & have[None]).sum(-1)          # (V, V)
    np.fill_diagonal(shared, 0)
    T = np.full((V, 4, 4), np.nan)
    T[root] = np.eye(4)
    done, warnings = {root}, []
    while len(done) < V:
        best = max(((shared[p, c], p, c) for p in done for c in range(V) if c not in done),
                   default=(0, -1, -1))
        n, p, c = best
        if n == 0:
            lonely = [names[c] for c in range(V) if c not in done]
            pairs = {names[c]: [names[o] for o in range(V) if shared[c, o]]
                     for c in range(V) if c not in done}
            detail = "; ".join(f"{c} shares views only with {', '.join(o)}" if o
                               else f"{c} shares a view with no camera" for c, o in pairs.items())
            raise CalibrationError(
                f"camera(s) {', '.join(lonely)} never see the board at the same time as camera(s) "
                f"{', '.join(names[d] for d in sorted(done))} ({detail}); record more frames where "
                f"the board is seen by {lonely[0]} and at least one of the others at once")
        # T_c_root = T_c_board @ T_board_p @ T_p_root over the frames both saw
        both = np.flatnonzero(have[p] & have[c])
        T_cp = _mean_pose([poses[c, f] @ np.linalg.inv(poses[p, f]) for f in both])
        T[c] = T_cp @ T[p]
        done.add(c)
        if n < 3:
            warnings.append(f"cameras {names[p]} and {names[c]} share only {n} board view(s); "
                            f"their relative pose is weakly determined, record more")
    return T, warnings


@contextmanager
def one_blas_thread():
    """Run OpenBLAS single-threaded inside the block.

    The adjustment's vectors are small (about 40k residuals); OpenBLAS still
    splits each dot product over threads, and on 2 busy cores (the pipeline or a
    training run beside us) each norm() then took 3.9 ms instead of 0.012 ms,
    making the adjustment 2-3x slower (5 cameras, 100 frame sets: 3.0 s instead of
    1.1 s). Uses threadpoolctl when installed, else OpenBLAS's own setter.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(1, user_api="blas"):
            yield
        return
    libs = []
    try:
        with open("/proc/self/maps") as fh:
            paths = {ln.split()[-1] for ln in fh
                     if "openblas" in ln.lower() and ln.rstrip().endswith(".so")}
    except OSError:
        paths = set()
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("64_", "", "_64_"):
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None) or \
                getattr(lib, f"openblas_get_num_threads{suffix}", None)
            put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None) or \
                getattr(lib, f"openblas_set_num_threads{suffix}", None)
            if get and put:
                libs.append((put, get()))
                put(1)
                break
    try:
        yield
    finally:
        for put, n in libs:
            put(n)


def bundle_adjust(T_cam: np.ndarray, T_board: np.ndarray, intr: np.ndarray, uv: np.ndarray,
                  mask: np.ndarray, object_points: np.ndarray, root: int,
                  refine_intrinsics: bool | np.ndarray = False, f_scale_px: float = 1.0,
                  max_nfev: int = 50):
    """Refine all poses by least squares on the reprojection error (soft_l1 loss).

    T_cam: (V, 4, 4) T_camera_root; T_board: (F, 4, 4) T_root_board; intr: (V, 9)
    fx fy cx cy k1 k2 p1 p2 k3; uv: (V, F, M, 2); mask: (V, F, M) observations used.
    refine_intrinsics: True (all 9), False, or a (9,) bool mask of those to adjust.
    The root camera stays at identity (it fixes the gauge). Returns T_cam, T_board,
    intr, residuals (V, F, M) px. The Jacobian is analytic (cv2.composeRT and
    cv2.projectPoints give the derivatives), sparse: a corner depends on its
    camera and its board only.
    """
    V, F = mask.shape[:2]
    pairs = [(v, f, np.flatnonzero(mask[v, f])) for v in range(V) for f in range(F) if mask[v, f].any()]
    slot = {v: k for k, v in enumerate(c for c in range(V) if c != root)}
    free = np.flatnonzero(np.broadcast_to(np.asarray(refine_intrinsics, bool), (N_INTR,)))
    nf = len(free)
    nc, nb = 6 * len(slot), 6 * F
    n_par = nc + nb + nf * V

    def pack(T):
        return np.concatenate([cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]])

    x0 = np.concatenate([*(pack(T_cam[v]) for v in slot), *(pack(T) for T in T_board),
                         intr[:, free].ravel()])

    def unpack(x):
        cp = np.zeros((V, 6))
        for v, k in slot.items():
            cp[v] = x[6 * k:6 * k + 6]
        it = intr.copy()
        it[:, free] = x[nc + nb:].reshape(V, nf)
        return cp, x[nc:nc + nb].reshape(F, 6), it

    # the Jacobian's pattern is fixed: per pair, 2n rows x (board 6 | camera 6 | intrinsics 9) columns
    rows, cols = [], []
    start = 0
    for v, f, ms in pairs:
        c = [nc + 6 * f + np.arange(6)]
        if v in slot:
            c.append(6 * slot[v] + np.arange(6))
        c.append(nc + nb + nf * v + np.arange(nf))
        c = np.concatenate(c)
        r = start + np.arange(2 * len(ms))
        rows.append(np.repeat(r, len(c)))
        cols.append(np.tile(c, len(r)))
        start += 2 * len(ms)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    target = np.concatenate([uv[v, f, ms].ravel() for v, f, ms in pairs])

    def model(x, with_jac: bool):
        cp, bp, it = unpack(x)
        pts, blocks = [], []
        for v, f, ms in pairs:
            K = np.array([[it[v, 0], 0, it[v, 2]], [0, it[v, 1], it[v, 3]], [0, 0, 1]])
            r3, t3, *d = cv2.composeRT(bp[f, :3], bp[f, 3:], cp[v, :3], cp[v, 3:])
            img, jac = cv2.projectPoints(object_points[ms], r3, t3, K, it[v, 4:])
            pts.append(img.ravel())
            if with_jac:
                dr1, dt1, dr2, dt2, er1, et1, er2, et2 = d   # d(r3|t3)/d(r1 t1 r2 t2)
                jr, jt = jac[:, :3], jac[:, 3:6]
                b = [jr @ dr1 + jt @ er1, jr @ dt1 + jt @ et1]
                if v in slot:
                    b += [jr @ dr2 + jt @ er2, jr @ dt2 + jt @ et2]
                b.append(jac[:, 6 + free])
                blocks.append(np.hstack(b).ravel())
        res = np.concatenate(pts) - target
        return res, (np.concatenate(blocks) if with_jac else None)

    def fun(x):
        return model(x, False)[0]

    def jac(x):
        return csr_matrix((model(x, True)[1], (rows, cols)), shape=(len(target), n_par))

    with one_blas_thread():
        sol = least_squares(fun, x0, jac=jac, loss="soft_l1", f_scale=f_scale_px, x_scale="jac",
                            method="trf", tr_solver="lsmr", max_nfev=max_nfev, xtol=1e-10, ftol=1e-9,
                            # loose inner solves stall on the intrinsics' correlated directions
                            tr_options={"atol": 1e-10, "btol": 1e-10})
    cp, bp, it = unpack(sol.x)
    T_cam = np.stack([to_T(c[:3], c[3:]) for c in cp])
    T_board = np.stack([to_T(b[:3], b[3:]) for b in bp])
    res = np.full(mask.shape, np.nan)
    err = np.linalg.norm(fun(sol.x).reshape(-1, 2), axis=1)
    k = 0
    for v, f, ms in pairs:
        res[v, f, ms] = err[k:k + len(ms)]
        k += len(ms)
    return T_cam, T_board, np.array(it, float), res


def calibrate_extrinsics(obs: Observations, K: list, dist: list, object_points: np.ndarray,
                         reference: int = 0, origin_sync: int | None = None,
                         refine_intrinsics: bool = False, min_corners: int = 6,
                         outlier_px: float = 4.0) -> Extrinsics:
    """The rig from board observations and per-camera intrinsics K (V, 3, 3), dist (V, 5).

    reference: the camera whose first full-enough board view sets the world frame,
    unless origin_sync names the frame set (its board lies on the floor).
    """
    names = obs.names
    P = board_poses(obs, K, dist, object_points, min_corners)           # (V, F, 4, 4)
    for v, n in enumerate(names):
        if not np.isfinite(P[v, :, 0, 0]).any():
            raise CalibrationError(
                f"camera {n}: no board view with {min_corners} or more corners spread over the "
                f"board; record the board closer to or more squarely in front of it")
    T_cam, warnings = spanning_tree(P, names, reference)
    have = np.isfinite(P[:, :, 0, 0])
    counts = obs.counts()
    F = len(obs.sync)
    f0 = _origin_frame(obs, have, reference, origin_sync)
    T_board = np.full((F, 4, 4), np.nan)
    for f in range(F):
        if have[:, f].any():
            v = int(np.argmax(np.where(have[:, f], counts[:, f], -1)))
            T_board[f] = np.linalg.inv(T_cam[v]) @ P[v, f]
    # a board seen by one camera only says nothing about the poses (only about intrinsics)
    views = have.sum(0)
    keep = np.flatnonzero((views >= (1 if np.any(refine_intrinsics) else 2)) | (np.arange(F) == f0))
    mask = obs.seen[:, keep] & have[:, keep, None]
    intr = np.stack([np.concatenate([[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], d[:5]])
                     for k, d in zip(np.asarray(K, float), np.asarray(dist, float))])
    uv = obs.uv[:, keep]
    args = dict(object_points=object_points, root=reference, refine_intrinsics=refine_intrinsics)
    T_cam, Tb, intr, res = bundle_adjust(T_cam, T_board[keep], intr, uv, mask, **args)
    # a second pass without the observations the robust loss already discounted
    bad = mask & (res > max(outlier_px, 5 * np.nanmedian(res)))
    if bad.any():
        mask &= ~bad
        T_cam, Tb, intr, res = bundle_adjust(T_cam, Tb, intr, uv, mask, **args)
        warnings.append(f"dropped {int(bad.sum())} corner observations with reprojection errors "
                        f"over {outlier_px} px")
    T_board[:] = np.nan   # unrefined single-view poses would only mislead
    T_board[keep] = Tb
    # world = the origin board turned z-up: T_board_world = FLOOR_FROM_BOARD (its own inverse)
    T_world_root = FLOOR_FROM_BOARD @ np.linalg.inv(T_board[f0])
    cams = []
    for v, n in enumerate(names):
        T = T_cam[v] @ np.linalg.inv(T_world_root)                    # T_camera_world
        fx, fy, cx, cy, *d = intr[v]
        cams.append(Camera(n, obs.sizes[v], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], d, T[:3, :3], T[:3, 3]))
    poses = np.einsum("ij,fjk->fik", T_world_root, T_board)
    used = np.zeros(obs.uv.shape[:2], bool)
    used[:, keep] = mask.any(-1)
    residuals = np.full(obs.uv.shape[:3], np.nan)
    residuals[:, keep] = res
    return Extrinsics(Rig(cams), poses, used, residuals, int(obs.sync[f0]), warnings)


def _origin_frame(obs: Observations, have: np.ndarray, reference: int, origin_sync: int | None) -> int:
    if origin_sync is not None:
        hit = np.flatnonzero(obs.sync == origin_sync)
        if not len(hit) or not have[:, hit[0]].any():
            raise CalibrationError(f"origin frame set {origin_sync}: no camera has a usable board "
                                   f"view there; pick a sync index where the board lies on the floor "
                                   f"in view, or leave --origin-sync out")
        return int(hit[0])
    counts = np.where(have[reference], obs.counts()[reference], 0)
    # the first view that shows most of the board: a corner of it gives a tilted floor
    good = np.flatnonzero(counts >= 0.6 * counts.max())
    return int(good[0])
