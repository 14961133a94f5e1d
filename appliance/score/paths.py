"""The tools' paths through a training session: samples on its frame-set clock (session.py)."""
from __future__ import annotations

import numpy as np


class Paths:
    """Every tool's samples on the session's frame-set clock, grown in place: t_s (N,), and per
    tool tip_mm and axis (N, 3), NaN where the tool was not seen."""

    def __init__(self, capacity: int = 1024):
        self.n = 0
        self._t = np.zeros(capacity)
        self._tip: dict[str, np.ndarray] = {}
        self._axis: dict[str, np.ndarray] = {}

    def frame(self, t_s: float) -> int:
        """Add a frame set at t_s; its index."""
        if self.n == len(self._t):
            grow = lambda a: np.concatenate([a, np.full((len(a),) + a.shape[1:], np.nan)])  # noqa: E731
            self._t = grow(self._t)
            self._tip = {k: grow(v) for k, v in self._tip.items()}
            self._axis = {k: grow(v) for k, v in self._axis.items()}
        self._t[self.n] = t_s
        self.n += 1
        return self.n - 1

    def put(self, name: str, i: int, tip: np.ndarray, axis: np.ndarray) -> None:
        if name not in self._tip:
            self._tip[name] = np.full((len(self._t), 3), np.nan)
            self._axis[name] = np.full((len(self._t), 3), np.nan)
        self._tip[name][i], self._axis[name][i] = tip, axis

    def merge(self, src: str, dst: str) -> None:
        """src's samples into dst where dst has none; src goes."""
        if src not in self._tip:
            return
        tip, axis = self._tip.pop(src), self._axis.pop(src)
        if dst not in self._tip:
            self._tip[dst], self._axis[dst] = tip, axis
            return
        empty = ~np.isfinite(self._tip[dst]).all(axis=1) & np.isfinite(tip).all(axis=1)
        self._tip[dst][empty], self._axis[dst][empty] = tip[empty], axis[empty]

    def names(self) -> list[str]:
        return sorted(self._tip)

    def view(self) -> Paths:
        """The samples so far, as they are now: what is added later is not in it."""
        v = Paths.__new__(Paths)
        v.n, v._t, v._tip, v._axis = self.n, self._t, dict(self._tip), dict(self._axis)
        return v

    def count(self, name: str) -> int:
        """Frame sets in which the tool was seen."""
        return int(np.isfinite(self._tip[name][:self.n]).all(axis=1).sum()) if name in self._tip else 0

    @property
    def t_s(self) -> np.ndarray:
        return self._t[:self.n]

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if name not in self._tip:
            return self.t_s, np.full((self.n, 3), np.nan), np.full((self.n, 3), np.nan)
        return self.t_s, self._tip[name][:self.n], self._axis[name][:self.n]
