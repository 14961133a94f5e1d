"""Scripted, seeded scenes: the bean-drop task, and random poses for the dataset.

Bean drop: the grasper comes in from the port (entering the views from an
edge), approaches a bean with open jaws, closes, lifts, carries it to a cup and
opens; then the next bean. Hand tremor and roll make every cycle different.
Two-handed: a second grasper does its own bean drop from the other port, with
its own beans, half a cycle behind the first.
"""
from __future__ import annotations

import numpy as np

from appliance.render.meshes import BEAN_SIZE_MM, BOX_MM
from appliance.render.scene import Bean, Grasper, Scene

PORTS = {"right": (105.0, -70.0, 160.0), "left": (-105.0, -70.0, 160.0)}
CUPS = ((55.0, 30.0), (-55.0, 35.0))
BEAN_Z = BEAN_SIZE_MM[2] / 2
OPEN_DEG, CLOSED_DEG = 48.0, 7.0
# (phase, seconds)
PHASES = (("enter", 1.0), ("approach", 1.0), ("close", 0.4), ("lift", 0.6),
          ("carry", 1.1), ("open", 0.4), ("retreat", 0.5))
CYCLE_S = sum(d for _, d in PHASES)
# the bean moves with the jaws from this far into "close" (eased) until this far into "open"
HOLD_FROM, LET_GO = 0.8, 0.3


def _ease(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


class BeanDrop:
    """A deterministic bean-drop clip: ``scene(t)`` for any time t >= 0 (seconds)."""

    def __init__(self, seed: int = 0, n_beans: int = 6, port: str = "right", marker: bool = False):
        rng = np.random.default_rng(seed)
        self.port = np.array(PORTS[port])
        self.marker = marker
        self.beans0 = [np.array([rng.uniform(-35, 35), rng.uniform(-20, 25), BEAN_Z])
                       for _ in range(n_beans)]
        self.yaw = rng.uniform(0, 360, n_beans)
        self.cup_of = rng.integers(0, len(CUPS), n_beans)
        self.drop_offset = rng.uniform(-6, 6, (n_beans, 2))
        self.tremor = rng.normal(size=(64, 3))
        self.roll0 = rng.uniform(-40, 40)

    def _tremor(self, t: float) -> np.ndarray:
        # smooth pseudo-random tremor (about 1 mm, 1-3 Hz)
        k = np.arange(1, 5)[:, None]
        return 0.5 * (np.sin(2 * np.pi * k * 0.7 * t + self.tremor[:4]) / k).sum(axis=0)

    def scene(self, t: float) -> Scene:
        n = len(self.beans0)
        cycle = min(int(t // CYCLE_S), n - 1) if t < n * CYCLE_S else n  # n = all done
        tc = t - cycle * CYCLE_S
        beans = []
        for i in range(n):
            done_pos = np.array([*np.add(CUPS[self.cup_of[i]], self.drop_offset[i]), 1.0 + BEAN_Z])
            beans.append(done_pos if i < cycle else self.beans0[i])
        hover_in = self.port + 0.25 * (np.array([0.0, 0.0, 30.0]) - self.port)
        if cycle >= n:  # finished: tool withdrawn to the edge of view
            g = Grasper(tuple(hover_in), tuple(self.port), self.roll0, OPEN_DEG)
            return self._make(t, g, beans)
        bean = self.beans0[cycle]
        above_bean = bean + (0, 0, 35.0)
        grip = bean + (0, 0, 11.0)  # wrist height so the jaw centre is at the bean
        cup = np.array([*CUPS[self.cup_of[cycle]], 0.0]) + (*self.drop_offset[cycle], 50.0)
        phase, s, start = None, 0.0, 0.0
        for name, dur in PHASES:
            if tc < start + dur or name == PHASES[-1][0]:
                phase, s = name, _ease((tc - start) / dur)
                break
            start += dur
        opening, holding = OPEN_DEG, False
        if phase == "enter":
            wrist = hover_in + s * (above_bean - hover_in)
        elif phase == "approach":
            wrist = above_bean + s * (grip - above_bean)
        elif phase == "close":
            wrist, opening = grip, OPEN_DEG + s * (CLOSED_DEG - OPEN_DEG)
            holding = s > HOLD_FROM
        elif phase == "lift":
            wrist, opening, holding = grip + s * (above_bean - grip), CLOSED_DEG, True
        elif phase == "carry":
            wrist, opening, holding = above_bean + s * (cup - above_bean), CLOSED_DEG, True
        elif phase == "open":
            wrist, opening = cup, CLOSED_DEG + s * (OPEN_DEG - CLOSED_DEG)
            holding = s < LET_GO
        else:  # retreat
            wrist = cup + s * (hover_in - cup)
        wrist = wrist + self._tremor(t)
        roll = self.roll0 + 25.0 * np.sin(0.6 * t)
        g = Grasper(tuple(wrist), tuple(self.port), roll, opening)
        if holding:
            beans[cycle] = g.jaw_center()
        elif phase in ("open", "retreat"):
            beans[cycle] = np.array([*np.add(CUPS[self.cup_of[cycle]], self.drop_offset[cycle]),
                                     1.0 + BEAN_Z])
        return self._make(t, g, beans)

    def events(self, t0: float, t1: float) -> list[tuple[float, str, int]]:
        """The task's true events between times t0 and t1: (t, "picked_up" | "placed", bean),
        in order. A bean is picked up when it starts moving with the jaws and placed when it
        leaves them for its cup (it lands there at once)."""
        start = {name: sum(d for _, d in PHASES[:k]) for k, (name, _) in enumerate(PHASES)}
        dur = dict(PHASES)
        eased = lambda s: float(np.arccos(1 - 2 * s) / np.pi)   # noqa: E731  (_ease's inverse)
        pick = start["close"] + dur["close"] * eased(HOLD_FROM)
        place = start["open"] + dur["open"] * eased(LET_GO)
        out = [(k * CYCLE_S + dt, kind, k) for k in range(len(self.beans0))
               for dt, kind in ((pick, "picked_up"), (place, "placed"))]
        return [e for e in out if t0 <= e[0] <= t1]

    def _make(self, t: float, g: Grasper, beans) -> Scene:
        return Scene(graspers=(g,), beans=tuple(Bean(tuple(map(float, b)), float(y))
                                                for b, y in zip(beans, self.yaw)),
                     time_s=t, cups_mm=CUPS, marker=self.marker)


class TwoHanded:
    """Two bean drops at once, one per port: ``scene(t)`` has both graspers (right port first)
    and both sets of beans."""

    def __init__(self, seed: int = 0, marker: bool = False):
        self.a = BeanDrop(seed=seed, port="right", marker=marker)
        self.b = BeanDrop(seed=seed + 1, port="left", marker=marker)

    def events(self, t0: float, t1: float) -> list[tuple[float, str, int, int]]:
        """The true events of both: (t, kind, bean, grasper), grasper 0 the right port's."""
        b_lag = CYCLE_S / 2
        out = [(t, kind, bean, 0) for t, kind, bean in self.a.events(t0, t1)]
        out += [(t - b_lag, kind, bean, 1) for t, kind, bean in self.b.events(t0 + b_lag, t1 + b_lag)]
        return sorted(out)

    def scene(self, t: float) -> Scene:
        a, b = self.a.scene(t), self.b.scene(t + CYCLE_S / 2)
        return Scene(graspers=a.graspers + b.graspers, beans=a.beans + b.beans, time_s=t,
                     cups_mm=CUPS, marker=a.marker)


def motion(graspers: int = 1, seed: int = 0, marker: bool = False):
    """The clip's task: one grasper's bean drop, or two at once."""
    return TwoHanded(seed, marker) if graspers == 2 else BeanDrop(seed=seed, marker=marker)


def random_scene(rng: np.random.Generator, marker: bool = True) -> Scene:
    """A random still scene for the dataset: 0-2 graspers, 0-8 beans, any pose."""
    graspers = []
    n_tools = rng.choice([1, 1, 1, 2, 0], p=[0.3, 0.3, 0.2, 0.15, 0.05])
    ports = list(PORTS.values())
    rng.shuffle(ports)
    x_half, y_half, _ = (v / 2 for v in BOX_MM)
    for k in range(n_tools):
        port = np.array(ports[k]) + rng.normal(0, 8, 3) * (1, 1, 0)
        wrist = np.array([rng.uniform(-75, 75), rng.uniform(-40, 60), rng.uniform(8, 70)])
        graspers.append(Grasper(tuple(wrist), tuple(port), rng.uniform(-180, 180),
                                rng.uniform(0, 65)))
    beans = []
    for _ in range(rng.integers(0, 9)):
        if rng.random() < 0.25:
            cx, cy = CUPS[rng.integers(len(CUPS))]
            c = (cx + rng.uniform(-8, 8), cy + rng.uniform(-8, 8), 1.0 + BEAN_Z)
        elif graspers and rng.random() < 0.2:
            c = tuple(graspers[0].jaw_center())
        else:
            c = (rng.uniform(-80, 80), rng.uniform(-45, 65), BEAN_Z)
        col = np.clip(np.array([0.55, 0.32, 0.16]) + rng.normal(0, 0.08, 3), 0.05, 0.95)
        beans.append(Bean(tuple(map(float, c)), float(rng.uniform(0, 360)), tuple(col)))
    return Scene(graspers=tuple(graspers), beans=tuple(beans), cups_mm=CUPS, marker=marker)
