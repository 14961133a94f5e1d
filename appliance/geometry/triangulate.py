"""Multi-view triangulation (paper eq. 3-5), view rejection, shaft direction (eq. 1-2).

Shapes: V views, N points. ``uv`` is (V, N, 2) in *undistorted* pixels unless a
function says otherwise; NaN marks a view that did not see a point. Projection
matrices ``P`` are (V, 3, 4). World units are millimetres.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from appliance.errors import GeometryError


def _check(P: np.ndarray, uv: np.ndarray, weights: np.ndarray | None):
    P = np.asarray(P, dtype=float)
    uv = np.asarray(uv, dtype=float)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise GeometryError(f"projection matrices: expected shape (V, 3, 4), got {P.shape}")
    if uv.ndim != 3 or uv.shape[-1] != 2:
        raise GeometryError(f"points: expected shape (V, N, 2) = views x points x xy, got {uv.shape}")
    if uv.shape[0] != P.shape[0]:
        raise GeometryError(f"points: {uv.shape[0]} views given for {P.shape[0]} cameras")
    if weights is not None:
        weights = np.asarray(weights, dtype=float)
        if weights.shape == (uv.shape[0],):
            weights = np.repeat(weights[:, None], uv.shape[1], axis=1)
        if weights.shape != uv.shape[:2]:
            raise GeometryError(f"weights: expected shape (V,) or (V, N) = {uv.shape[:2]}, "
                                f"got {weights.shape}")
    return P, uv, weights


def dlt(P: np.ndarray, uv: np.ndarray, weights: np.ndarray | None = None,
        iterations: int = 2) -> np.ndarray:
    """Triangulate (V, N, 2) undistorted pixels -> (N, 3) world points.

    For each view the rows H_i M_i of eq. 3 are stacked into G (eq. 5); X is the
    right singular vector of G's smallest singular value. A row's algebraic
    residual is the pixel residual times the point's depth in that view, so the
    rows are divided by the depth of the previous solution (``iterations``
    re-solves): the result is then, to first order, the least-squares solution
    in pixels. Each view's rows are also scaled by its weight (e.g. keypoint
    confidence). Points seen in fewer than two views are NaN.
    """
    P, uv, w = _check(P, uv, weights)
    seen = np.all(np.isfinite(uv), axis=-1)  # (V, N)
    if w is not None:
        seen &= np.isfinite(w) & (w > 0)
    c, Pn = _conditioned(P.tobytes(), P.shape[0])
    xy = np.where(seen[..., None], uv, 0.0)
    r = xy[..., None] * Pn[:, None, 2:3, :] - Pn[:, None, :2, :]    # (V, N, 2, 4): eq. 3's two rows
    # G^T G (eq. 5) as a weighted sum of each view's two rows' outer products (V, N, 4, 4), made
    # once: a re-solve only re-weights them.
    O = np.einsum("vnki,vnkj->vnij", r, r)
    w2 = seen.astype(float) if w is None else np.where(seen, w, 0.0) ** 2
    s2 = w2
    with np.errstate(invalid="ignore", divide="ignore"):
        for it in range(iterations + 1):
            # smallest eigenvector of the 4x4 G^T G: much cheaper than a batched SVD of G
            _, vecs = np.linalg.eigh(np.einsum("vn,vnij->nij", s2, O))
            Yh = vecs[:, :, 0]
            if it < iterations:
                d = (Pn[:, 2, :] @ Yh.T) / Yh[:, 3]                      # (V, N) depth / 100
                s2 = w2 / np.where(np.isfinite(d) & (d > 1e-3), d, 1.0) ** 2
        Y = Yh[:, :3] / Yh[:, 3:4]
    X = Y * 100.0 + c
    X[seen.sum(axis=0) < 2] = np.nan
    return X


@functools.lru_cache(maxsize=64)
def _conditioned(P_bytes: bytes, V: int) -> tuple[np.ndarray, np.ndarray]:
    """The world frame conditioned for eq. 5: centred on the cameras, in 100 mm units, each
    (3, 4) scaled so that m3 . X is the depth / 100. Returns the centre (3,) and the (V, 3, 4)
    matrices in that frame; a rig's are made once."""
    P = np.frombuffer(P_bytes, float).reshape(V, 3, 4)
    centers = np.array([_center(p) for p in P])
    c = centers.mean(axis=0) if np.all(np.isfinite(centers)) else np.zeros(3)
    T = np.eye(4)
    T[:3, :3] *= 100.0
    T[:3, 3] = c
    Pn = P @ T
    Pn = Pn / np.linalg.norm(Pn[:, 2, :3], axis=1)[:, None, None]
    for a in (c, Pn):
        a.setflags(write=False)
    return c, Pn


def _center(P: np.ndarray) -> np.ndarray:
    """Camera centre of a (3, 4) projection matrix (its right null vector)."""
    M = P[:, :3]
    try:
        return -np.linalg.solve(M, P[:, 3])
    except np.linalg.LinAlgError:
        return np.full(3, np.nan)


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(V, 3, 4) x (N, 3) -> (V, N, 2) undistorted pixels."""
    Xh = np.concatenate([X, np.ones((len(X), 1))], axis=1)
    p = np.einsum("vij,nj->vni", P, Xh)
    with np.errstate(invalid="ignore", divide="ignore"):
        return p[..., :2] / p[..., 2:3]


@dataclass(frozen=True)
class Triangulation:
    """Result of robust triangulation.

    X: (N, 3) world mm (NaN where fewer than two views agree).
    used: (V, N) bool, the views each point was finally solved from.
    error_px: (V, N) reprojection distance of every *observed* view (NaN if unseen).
    """

    X: np.ndarray
    used: np.ndarray
    error_px: np.ndarray


def triangulate_robust(P: np.ndarray, uv: np.ndarray, weights: np.ndarray | None = None,
                       threshold_px: float = 8.0, min_views: int = 2) -> Triangulation:
    """DLT with view rejection. A point whose all-view solution reprojects more than
    ``threshold_px`` from some view is solved again from every pair of its views (one
    batched DLT); the pair that the most views agree with (within the threshold; then
    the least clipped error) names the inliers, which are solved together and checked
    once more. Greedy one-view-at-a-time removal cannot do this: with two bad views,
    dropping either leaves the other as the worst, so it cannot tell them from good
    ones. At least ``min_views`` are kept (the best-fitting, if fewer agree)."""
    P, uv, w = _check(P, uv, weights)
    if min_views < 2:
        raise GeometryError(f"min_views must be at least 2, got {min_views}")
    V, N = uv.shape[:2]
    used = np.all(np.isfinite(uv), axis=-1)
    if w is not None:
        used &= np.isfinite(w) & (w > 0)
    X = dlt(P, np.where(used[..., None], uv, np.nan), w)
    err = _errors(P, X, uv)
    bad = (np.where(used, err, -np.inf).max(axis=0) > threshold_px) & (used.sum(axis=0) > min_views)
    if bad.any():
        idx = np.nonzero(bad)[0]
        used[:, idx] = _consensus(P, uv[:, idx], None if w is None else w[:, idx], used[:, idx],
                                  threshold_px, min_views)
        X[idx] = dlt(P, np.where(used[:, idx, None], uv[:, idx], np.nan), None if w is None else w[:, idx])
        err[:, idx] = _errors(P, X[idx], uv[:, idx])
    err[~np.all(np.isfinite(uv), axis=-1)] = np.nan
    return Triangulation(X=X, used=used & np.isfinite(X[:, 0])[None, :], error_px=err)


def _errors(P: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(V, N) reprojection distance of (N, 3) points from (V, N, 2) observations."""
    return np.linalg.norm(project(P, X) - uv, axis=-1)


@functools.lru_cache(maxsize=16)
def _pairs(V: int) -> np.ndarray:
    return np.array([(i, j) for i in range(V) for j in range(i + 1, V)])


def _consensus(P, uv, w, seen, threshold_px: float, min_views: int) -> np.ndarray:
    """(V, n) inlier views of n points: the best-supported two-view hypothesis, refit."""
    V, n = seen.shape
    pairs = _pairs(V)                                           # (H, 2)
    H = len(pairs)
    mask = np.zeros((H, V, n), bool)
    mask[np.arange(H), pairs[:, 0]] = True
    mask[np.arange(H), pairs[:, 1]] = True
    mask &= seen[None]
    mask = mask.transpose(1, 0, 2).reshape(V, H * n)            # (V, H*n): hypothesis h, point j
    uv_h = np.tile(uv, (1, H, 1))
    # hypotheses only score inliers: one depth re-weighting is enough (the refit below has two)
    Xh = dlt(P, np.where(mask[..., None], uv_h, np.nan), None if w is None else np.tile(w, (1, H)),
             iterations=1)
    err = _errors(P, Xh, uv_h).reshape(V, H, n)
    err = np.where(seen[:, None] & ~np.isnan(err), err, np.inf)
    inl = err <= threshold_px
    score = inl.sum(axis=0) - np.minimum(err, threshold_px).sum(axis=0) / (threshold_px * (V + 1))
    score[~np.isfinite(Xh[:, 0]).reshape(H, n)] = -np.inf
    best = np.argmax(score, axis=0)                             # (n,)
    cols = np.arange(n)
    inliers = inl[:, best, cols]                                 # (V, n)
    # refit on the inliers; views within the threshold of the refit are the answer
    Xr = dlt(P, np.where(inliers[..., None], uv, np.nan), w)
    e = np.where(seen, np.fmin(_errors(P, Xr, uv), np.inf), np.inf)  # fmin: NaN -> inf
    ok = np.isfinite(Xr[:, 0])
    refit = e <= threshold_px
    keep = np.where(ok & (refit.sum(axis=0) >= inliers.sum(axis=0)), refit, inliers)
    short = keep.sum(axis=0) < min_views
    if short.any():  # too few agree: keep the best-fitting min_views of the hypothesis
        e_best = err[:, best, cols]
        rank = np.argsort(np.argsort(e_best, axis=0), axis=0)
        keep[:, short] = (rank < min_views)[:, short] & seen[:, short]
    return keep


def shaft_direction(rays_wrist: np.ndarray, rays_shaft: np.ndarray,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """Shaft axis direction from per-view viewing rays (eq. 1-2), up to sign.

    rays_wrist, rays_shaft: (V, 3) world-frame rays from each camera centre through
    the wrist and through the shaft keypoint (NaN rows = view unused). Each view's
    plane normal n_i = r_w x r_a (eq. 1); u solves N u = 0 (eq. 2) as the right
    singular vector of the smallest singular value. Needs two or more views with
    distinct planes; returns (3,) unit vector, or NaN if underdetermined.
    """
    rw = np.asarray(rays_wrist, dtype=float)
    ra = np.asarray(rays_shaft, dtype=float)
    if rw.shape != ra.shape or rw.ndim != 2 or rw.shape[1] != 3:
        raise GeometryError(f"shaft rays: expected two (V, 3) arrays, got {rw.shape} and {ra.shape}")
    n = np.cross(rw, ra)
    norm = np.linalg.norm(n, axis=1)
    ok = np.isfinite(norm) & (norm > 1e-9)
    if weights is not None:
        wts = np.asarray(weights, dtype=float)
        ok &= np.isfinite(wts) & (wts > 0)
    if ok.sum() < 2:
        return np.full(3, np.nan)
    N = n[ok] / norm[ok, None]
    if weights is not None:
        N = N * wts[ok, None]
    _, s, vt = np.linalg.svd(N)
    if s.size >= 2 and s[1] < 1e-6:  # all planes coincide: no unique axis
        return np.full(3, np.nan)
    return vt[-1] / np.linalg.norm(vt[-1])


def orient_shaft(u: np.ndarray, wrist: np.ndarray, shaft_point: np.ndarray) -> np.ndarray:
    """Sign the axis ``u`` so it points from the shaft towards the wrist (the paper's
    X_a -> X_w), using any 3D point on the shaft side (e.g. its triangulation)."""
    if not np.all(np.isfinite(u)):
        return u
    return u if np.dot(wrist - shaft_point, u) >= 0 else -u
