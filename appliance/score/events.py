"""Task events of the bean drop from the tracked poses: a bean picked up, placed in a cup,
dropped.

Per tool, three states:

- free;
- gripping: a bean between the jaws (within ``grip_mm`` of the jaw tips' midpoint) and the
  tips closed (``grip_gap_mm``). It becomes *picked up* once the bean has moved ``lift_mm``
  from where it lay while still between the jaws (or, hidden by them, the closed jaws have
  moved that far): the bean moves with the jaws. The event's time is when the jaws closed
  on it;
- holding, until the tips open past ``open_gap_mm`` or the bean is seen ``release_mm`` from
  them: it is let go, at the last frame set the tips were still within ``grip_gap_mm``.

A bean let go is *pending* until its outcome is known. If it comes to rest (stays within
``rest_mm`` for ``rest_s``, below ``rest_max_z_mm``, not between any jaws) within
``fall_radius_mm`` of where it was let go, it is placed if it lies inside a cup's footprint
and dropped if not. The cups' walls hide most beans that fall in, so a bean not seen at rest
within ``settle_s`` is decided by where it was let go: over a cup (``rim_margin_mm`` beyond
its radius at most) placed, elsewhere dropped out of view. A bean lying in a cup before it
was let go is never the one that fell: only a bean track that the release did not find
already lying there counts.

A tool that goes out of view holding a bean and comes back with open jaws let it go out of
sight: that transfer is *lost* (neither placed nor dropped; the instructor sees it).

Plain data in and out: ``update(t_s, tools, beans)`` takes what one frame set saw and returns
the events decided in it (``SessionEvent``; a placement is returned when it is decided,
carrying the time the bean left the jaws).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from appliance.config.score import Score
from appliance.publish.schema import SessionEvent

CLOSED_BEFORE_S = 0.5    # a bean found between closed jaws was gripped when they closed, at most this before
OPEN_FRAMES = 2          # open tips let go of the bean in this many frame sets in a row (one is a glitch)
GRIP_LOST_S = 1.5        # a gripped bean out of sight this long, the jaws not gone with it, ends the grip


@dataclass(frozen=True)
class ToolSeen:
    """A tool in one frame set: tip_mm (3,) the jaw tips' midpoint, wrist_mm (3,) (NaN if not
    solved), gap_mm between the tips."""

    tip_mm: np.ndarray
    wrist_mm: np.ndarray
    gap_mm: float

    def reach_mm(self, p: np.ndarray) -> float:
        """How far p is from the jaws: from the segment wrist -> tip (a bean sits anywhere
        along them), or from the tip if the wrist is not solved."""
        if not np.isfinite(self.wrist_mm).all():
            return float(np.linalg.norm(p - self.tip_mm))
        d = self.tip_mm - self.wrist_mm
        s = np.clip((p - self.wrist_mm) @ d / max(d @ d, 1e-9), 0.0, 1.0)
        return float(np.linalg.norm(p - (self.wrist_mm + s * d)))


@dataclass(frozen=True)
class BeanSeen:
    """A bean in one frame set: its track id, position_mm (3,), held: the tracker's last
    position for a bean it lost (no evidence of where the bean is now)."""

    track_id: int
    position_mm: np.ndarray
    held: bool = False


@dataclass
class _Hand:
    state: str = "free"                 # free | gripping | holding
    closed: bool = False                # the tips within grip_gap_mm now
    closed_s: float = 0.0               # when they last closed (start of this closed spell)
    first_s: float | None = None        # when this tool was first seen
    closed_tip_mm: np.ndarray | None = None    # the tip then
    since_s: float = 0.0                # gripping: when the jaws closed on the bean
    bean: int = -1                      # the bean's track id
    lay_mm: np.ndarray | None = None    # where the bean lay when gripped
    seen_s: float = 0.0                 # when the bean was last seen between the jaws
    bean_mm: np.ndarray | None = None   # where it was then
    from_cup: int | None = None
    still_s: float = 0.0                # holding: when the tips were last closed on it
    away_s: float | None = None         # holding: since when the bean has been seen away from the jaws
    open_n: int = 0                     # holding: frame sets in a row the tips have been open
    seen_tool_s: float | None = None    # when the tool was last seen
    tip_mm: np.ndarray | None = None    # where its tip was then


@dataclass
class _Pending:
    tool: str
    bean: int
    t_s: float
    at_mm: np.ndarray                   # where it was let go
    lying: set[int] = field(default_factory=set)   # bean tracks lying near there at the time


@dataclass
class _Rest:
    anchor_mm: np.ndarray
    since_s: float


class BeanTask:
    """The bean-drop task's event detector (module docstring)."""

    def __init__(self, cfg: Score):
        self.cfg = cfg
        self.cups = np.array([c.center_mm for c in cfg.cups], float).reshape(-1, 3)
        self.radii = np.array([c.radius_mm for c in cfg.cups], float)
        self.hands: dict[str, _Hand] = {}
        self.pending: list[_Pending] = []
        self.rest: dict[int, _Rest] = {}
        self.first_s: float | None = None
        self.sighted: dict[int, tuple[np.ndarray, float]] = {}   # bean -> (where, when) last seen lying

    # -- helpers ---------------------------------------------------------------------------
    def cup_at(self, p: np.ndarray, margin_mm: float = 0.0) -> int | None:
        """The cup whose footprint (radius + margin, seen from above) holds p, if any."""
        if not len(self.cups):
            return None
        d = np.linalg.norm(self.cups[:, :2] - p[:2], axis=1) - self.radii - margin_mm
        k = int(np.argmin(d))
        return k if d[k] <= 0 else None

    def _at_rest(self, b: BeanSeen, t_s: float) -> bool:
        r = self.rest.get(b.track_id)
        return (r is not None and t_s - r.since_s >= self.cfg.rest_s
                and b.position_mm[2] <= self.cfg.rest_max_z_mm)

    @staticmethod
    def _between(tool: ToolSeen, beans: list[BeanSeen], within_mm: float) -> BeanSeen | None:
        """The bean nearest the jaws, if within within_mm of them."""
        best, dist = None, within_mm
        for b in beans:
            d = tool.reach_mm(b.position_mm)
            if d <= dist:
                best, dist = b, d
        return best

    @staticmethod
    def _near(p: np.ndarray, beans: list[BeanSeen], within_mm: float) -> BeanSeen | None:
        return next((b for b in beans if np.linalg.norm(b.position_mm - p) <= within_mm), None)

    @staticmethod
    def _event(kind, t_s, tool, bean, p, **kw) -> SessionEvent:
        pos = None if p is None else [round(float(v), 2) for v in p]
        return SessionEvent(t_s=round(float(t_s), 3), kind=kind, tool=tool, bean=int(bean),
                            position_mm=pos, **kw)

    # -- one frame set -----------------------------------------------------------------------
    def update(self, t_s: float, tools: dict[str, ToolSeen], beans: list[BeanSeen]) -> list[SessionEvent]:
        if self.first_s is None:
            self.first_s = t_s
        fresh = [b for b in beans if not b.held]
        for b in fresh:                                   # rest: within rest_mm of one place
            r = self.rest.get(b.track_id)
            if r is None or np.linalg.norm(b.position_mm - r.anchor_mm) > self.cfg.rest_mm:
                self.rest[b.track_id] = _Rest(b.position_mm.copy(), t_s)
        alive = {b.track_id for b in beans}
        for k in [k for k in self.rest if k not in alive]:
            del self.rest[k]
        for b in fresh:
            if self._at_rest(b, t_s):
                self.sighted[b.track_id] = (b.position_mm.copy(), t_s)
        for k in [k for k, (_, s) in self.sighted.items() if t_s - s > GRIP_LOST_S]:
            del self.sighted[k]
        events: list[SessionEvent] = []
        for name, tool in tools.items():
            events += self._hand(name, self.hands.setdefault(name, _Hand()), tool, fresh, t_s)
        for name, hand in self.hands.items():             # a tool out of view keeps what it holds
            if name not in tools and hand.state == "gripping" and t_s - hand.seen_s > GRIP_LOST_S:
                hand.state = "free"
        events += self._settle(t_s, tools, fresh)
        return events

    def _hand(self, name: str, hand: _Hand, tool: ToolSeen, fresh: list[BeanSeen], t_s: float) -> list[SessionEvent]:
        c = self.cfg
        tip = tool.tip_mm
        away, hand.seen_tool_s, last_tip, hand.tip_mm = hand.seen_tool_s, t_s, hand.tip_mm, tip.copy()
        if (hand.state == "holding" and away is not None and t_s - away > c.max_gap_s
                and tool.gap_mm > c.open_gap_mm):
            # out of view holding the bean, back without it: where it went was not seen
            hand.state, hand.closed, hand.open_n = "free", False, 0
            # cup: the one it was last seen over, if any (for the instructor; not counted placed)
            return [self._event("lost", away, name, hand.bean, last_tip, cup=self.cup_at(last_tip, c.rim_margin_mm),
                                seen=False, confirmed_s=round(t_s, 3))]
        closed = tool.gap_mm <= c.grip_gap_mm if hand.state != "holding" else tool.gap_mm <= c.open_gap_mm
        if closed and not hand.closed:
            hand.closed_s, hand.closed_tip_mm = t_s, tip.copy()
        hand.closed = closed
        if hand.first_s is None:
            hand.first_s = t_s
        near = self._between(tool, fresh, c.grip_mm)
        if hand.state == "free":
            if near is not None and closed:
                hand.state, hand.bean, hand.since_s = "gripping", near.track_id, t_s
                hand.lay_mm = near.position_mm.copy()
                hand.seen_s, hand.bean_mm = t_s, near.position_mm.copy()
                hand.from_cup = self.cup_at(near.position_mm) if self._at_rest(near, t_s) else None
            elif closed and near is None:
                # the jaws closed where a bean lay a moment ago and hide it now (most views see a
                # bean under the jaws only until they close on it)
                now = {b.track_id for b in fresh}
                hid = [(tool.reach_mm(p), k, p, s) for k, (p, s) in self.sighted.items()
                       if k not in now and tool.reach_mm(p) <= c.grip_mm]
                if hid:
                    _, k, p, s = min(hid, key=lambda h: h[0])
                    hand.state, hand.bean, hand.since_s = "gripping", k, s
                    hand.lay_mm, hand.seen_s, hand.bean_mm = p.copy(), s, p.copy()
                    hand.from_cup = self.cup_at(p)
            return []
        if hand.state == "gripping":
            if not closed:
                hand.state = "free"
                return []
            # the bean gripped, not another one that lies near the jaws too
            near = next((b for b in fresh if b.track_id == hand.bean and tool.reach_mm(b.position_mm) <= c.grip_mm),
                        None)
            if near is not None:
                hand.bean, hand.seen_s, hand.bean_mm = near.track_id, t_s, near.position_mm.copy()
                lifted = np.linalg.norm(near.position_mm - hand.lay_mm) >= c.lift_mm
            else:
                if self._near(hand.lay_mm, fresh, 2 * c.rest_mm) is not None:
                    hand.state = "free"             # the jaws moved off a bean that stayed put
                    return []
                # hidden by the jaws: they carried it off if they went far enough that it would
                # be seen again where it lay (release_mm), and it is not
                lifted = np.linalg.norm(tip - hand.closed_tip_mm) >= c.release_mm
                if not lifted and t_s - hand.seen_s > GRIP_LOST_S:
                    hand.state = "free"
                    return []
            if not lifted:
                return []
            hand.state, hand.still_s = "holding", t_s
            # picked up again before it settled: the bean let go, or one that came to lie where
            # it fell; by the same tool, one transfer (its jaws slipped open a moment), no event
            again = [p for p in self.pending if p.bean == hand.bean or (
                hand.bean not in p.lying and np.linalg.norm((p.at_mm - hand.lay_mm)[:2]) <= c.fall_radius_mm)]
            self.pending = [p for p in self.pending if p not in again]
            if hand.closed_s <= hand.first_s or any(p.tool == name for p in again):
                return []       # in the jaws when the session started or the tool came into view; or again
            if hand.lay_mm[2] <= c.rest_max_z_mm:   # gripped where it lay
                # when the jaws closed on it: a bean seen late between them (a detector that looks
                # at beans only now and then) was gripped when they closed, up to CLOSED_BEFORE_S before
                t = max(hand.closed_s, hand.since_s - CLOSED_BEFORE_S)
                return [self._event("picked_up", t, name, hand.bean, hand.lay_mm, cup=hand.from_cup)]
            # first seen in the jaws in the air (hidden when they closed): when they closed
            return [self._event("picked_up", hand.closed_s, name, hand.bean, hand.closed_tip_mm)]
        # holding (closed here: within open_gap_mm, the hysteresis)
        if tool.gap_mm <= c.grip_gap_mm:
            hand.still_s = t_s
        if near is not None and near.track_id != hand.bean and self._at_rest(near, t_s):
            near = None                             # a bean lying where the jaws pass is not the one held
        if near is not None:
            hand.bean, hand.seen_s, hand.bean_mm = near.track_id, t_s, near.position_mm.copy()
        # slipped: the held bean seen away from the jaws, and none between them, for rest_s (one
        # frame set's misplaced bean, or a track that jumped to another bean, is not a slip)
        away = near is None and any(b.track_id == hand.bean and tool.reach_mm(b.position_mm) >= c.release_mm
                                    for b in fresh)
        hand.away_s = (hand.away_s if hand.away_s is not None else t_s) if away else None
        slipped = hand.away_s is not None and t_s - hand.away_s >= c.rest_s
        hand.open_n = 0 if closed else hand.open_n + 1
        if hand.open_n >= OPEN_FRAMES or slipped:
            at = hand.bean_mm if hand.bean_mm is not None and t_s - hand.seen_s <= c.rest_s else tip
            lying = {b.track_id for b in fresh if b.track_id != hand.bean and self._at_rest(b, t_s)
                     and np.linalg.norm((b.position_mm - at)[:2]) <= c.fall_radius_mm}
            # opened: it went when the tips passed grip_gap_mm, not open_gap_mm (the hysteresis)
            went_s = hand.away_s if slipped else hand.still_s
            self.pending.append(_Pending(name, hand.bean, went_s, np.array(at, float), lying))
            hand.state, hand.away_s, hand.open_n = "free", None, 0
        return []

    def _settle(self, t_s: float, tools: dict[str, ToolSeen], fresh: list[BeanSeen]) -> list[SessionEvent]:
        c = self.cfg
        out, left = [], []
        free = [b for b in fresh if all(t.reach_mm(b.position_mm) > c.grip_mm for t in tools.values())]
        for p in self.pending:
            landed = [b for b in free if (b.track_id == p.bean or b.track_id not in p.lying)
                      and np.linalg.norm((b.position_mm - p.at_mm)[:2]) <= c.fall_radius_mm
                      and self._at_rest(b, t_s)]
            if landed:
                b = min(landed, key=lambda b: np.linalg.norm((b.position_mm - p.at_mm)[:2]))
                cup = self.cup_at(b.position_mm)
                kind = "placed" if cup is not None else "dropped"
                out.append(self._event(kind, p.t_s, p.tool, p.bean, b.position_mm, cup=cup,
                                       confirmed_s=round(t_s, 3)))
            elif t_s - p.t_s > c.settle_s:
                cup = self.cup_at(p.at_mm, c.rim_margin_mm)
                kind = "placed" if cup is not None else "dropped"
                out.append(self._event(kind, p.t_s, p.tool, p.bean, p.at_mm, cup=cup, seen=False,
                                       confirmed_s=round(t_s, 3)))
            else:
                left.append(p)
        self.pending = left
        return out

    def finish(self, t_s: float) -> list[SessionEvent]:
        """At the session's end: beans still pending are decided by where they were let go."""
        out = []
        for p in self.pending:
            cup = self.cup_at(p.at_mm, self.cfg.rim_margin_mm)
            out.append(self._event("placed" if cup is not None else "dropped", p.t_s, p.tool, p.bean,
                                   p.at_mm, cup=cup, seen=False, confirmed_s=round(t_s, 3)))
        self.pending = []
        return out
