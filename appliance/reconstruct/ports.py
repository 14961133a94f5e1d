"""The shaft through its trocar port (paper eq. 1-2 checked against the box's ports).

Two views' shaft planes always meet, so eq. 1-2 from two views cannot be checked; the ports
(``reconstruct.ports``, rig mm) can: a grasper's shaft runs from its port to its wrist, and the
views' shaft points say which port.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.geometry.triangulate import project
from appliance.skeleton import SHAFT


def through_port(wrist: np.ndarray, u: np.ndarray, ports: np.ndarray,
                 max_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The shaft direction (3,) through the trocar port (of ports (M, 3)) nearest in angle to
    the measured ``u``, and that port; (u, NaN) if none is within ``max_deg`` or u is unknown."""
    none = (u, np.full(3, np.nan))
    if not len(ports) or not np.isfinite(wrist).all() or not np.isfinite(u).all():
        return none
    d = wrist[None] - ports                       # port -> wrist, like u
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    k = int(np.argmax(d @ u))
    if d[k] @ u < np.cos(np.radians(max_deg)):
        return none
    return d[k], ports[k].copy()


@dataclass(frozen=True)
class Ports:
    """ports (M, 3) rig mm; max_deg: how far from eq. 1-2's axis a port may lie; reject_px: the
    reconstruction's view-rejection threshold (px); P (V, 3, 4) the rig's projections."""

    ports: np.ndarray
    max_deg: float
    reject_px: float
    P: np.ndarray
    prior_mm: float = 30.0         # a tracked tool this near gives its shaft direction

    def shaft(self, wrist: np.ndarray, u: np.ndarray, und: np.ndarray, w: np.ndarray,
              shafts: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The shaft direction (3,), shaft -> wrist, and the port (3,) it runs through (NaN: none) of
        a tool with this ``wrist`` (3,), eq. 1-2 axis ``u`` (3,), keypoints ``und`` (V, 4, 2)
        undistorted px and weights ``w`` (V, 4); ``shafts`` as for ``prior``.

        The port is the one whose line to the wrist the views' shaft points fit (``fit``), not
        the one eq. 1-2 points nearest: two views' planes always meet, so eq. 1-2 from two views
        cannot be checked, and from more one stray shaft point turns it tens of degrees. A tracked
        tool keeps its track's port (a tool does not change trocars while tracked) unless another
        port fits more views, and two at least (one view's stray point fits a line as well as its
        own shaft); an untracked one takes a port that two views fit. Otherwise eq. 1-2 near a
        port, or alone, or the track's own direction. Both ways a wrong shaft held itself: the head
        model's followed detections carry no shaft point to correct it (issue 20)."""
        u_eq, port_eq = through_port(wrist, u, self.ports, self.max_deg)
        held, held_port = through_port(wrist, self.prior(wrist, shafts), self.ports, self.max_deg)
        if len(self.ports) and np.isfinite(wrist).all():
            count, cost = self.fit(wrist, und, w)
            best = int(np.lexsort((cost, -count))[0])      # the most views, then the nearest
            tracked = np.isfinite(held_port).all()
            k = int(np.argmin(np.linalg.norm(self.ports - held_port, axis=1))) if tracked else best
            if count[best] >= 2 and (not tracked or count[best] > count[k]):
                d = wrist - self.ports[best]
                return d / np.linalg.norm(d), self.ports[best].copy()
            if tracked:
                return held, held_port
        if np.isfinite(port_eq).all() or np.isfinite(u_eq).all():
            return u_eq, port_eq
        return held, held_port          # the tracked tool's own direction where no port is known (or NaN)

    def fit(self, wrist: np.ndarray, und: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per port (M,): in how many views the shaft point (und (V, 4, 2) undistorted px, weights
        w (V, 4)) lies within twice ``reject_threshold_px`` of the line from that port to ``wrist``
        (3,) as the view sees it, and the sum of those distances, each capped at 3 x the threshold.
        Twice: a shaft point, on a bare shaft, is placed less surely than the head's keypoints (the
        pose model's on the fake clip: 5.4 px from the line through the tool's port at the median,
        12.7 px at the 90th percentile; from the other port's 115 px, 5 % of them within 20 px)."""
        d = wrist - self.ports
        d = d / np.linalg.norm(d, axis=1, keepdims=True)                       # (M, 3) port -> wrist
        ends = np.stack([np.broadcast_to(wrist, d.shape), wrist - 10.0 * d], axis=1)       # (M, 2, 3)
        line = project(self.P, ends.reshape(-1, 3))
        line = line.reshape(len(self.P), len(d), 2, 2)                           # (V, M, 2, 2): wrist, 10 mm up
        a, e = line[:, :, 0], line[:, :, 1] - line[:, :, 0]
        q = und[:, None, SHAFT] - a                                               # (V, M, 2)
        t = np.clip(np.sum(q * e, axis=-1) / np.sum(e * e, axis=-1), 0.0, None)  # not past the wrist
        dist = np.linalg.norm(q - t[..., None] * e, axis=-1)                    # (V, M)
        seen = (w[:, SHAFT] > 0)[:, None] & np.isfinite(dist)
        count = (seen & (dist <= 2 * self.reject_px)).sum(axis=0)
        cost = np.where(seen, np.minimum(dist, 3 * self.reject_px), 0.0).sum(axis=0)
        return count, cost

    def prior(self, wrist: np.ndarray, tracked: np.ndarray | None) -> np.ndarray:
        """The shaft direction (3,) of the tracked tool (of ``tracked`` (T, 6): wrist, shaft
        direction; None: no tracker) whose wrist was nearest ``wrist``, within
        ``prior_shaft_mm``, else NaN: it picks the port, or stands in where there are none."""
        if tracked is None or not len(tracked) or not np.isfinite(wrist).all():
            return np.full(3, np.nan)
        d = np.linalg.norm(tracked[:, :3] - wrist, axis=1)
        i = int(np.argmin(d))
        return tracked[i, 3:].copy() if d[i] <= self.prior_mm else np.full(3, np.nan)
