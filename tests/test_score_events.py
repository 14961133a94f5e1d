"""The bean-drop task's events (score/events.py) on scripted tool and bean paths."""
import numpy as np

from appliance.config.score import Cup, Score
from appliance.score.events import BeanSeen, BeanTask, ToolSeen

FPS = 30.0
CFG = Score(cups=[Cup(center_mm=(55.0, 30.0, 0.0)), Cup(center_mm=(-55.0, 35.0, 0.0))])
BEAN0 = np.array([0.0, 0.0, 2.5])
CUP0 = np.array([55.0, 30.0, 3.5])


def _lerp(a, b, s):
    s = min(max(s, 0.0), 1.0)
    return np.asarray(a, float) + s * (np.asarray(b, float) - np.asarray(a, float))


def transfer(t, to=(55.0, 30.0), bean_seen_held=True, landing="hidden"):
    """A tool that grips BEAN0 at 1.0-1.3 s, lifts it to 40 mm by 1.8 s, carries it over ``to``
    by 3.0 s and opens at 3.2-3.4 s. landing: "hidden" (the bean vanishes: in a cup's shadow or
    out of view), "seen" (it lies under the release point from 3.35 s)."""
    over = np.array([to[0], to[1], 40.0])
    tip = (_lerp(BEAN0 + (0, 0, 30), BEAN0, t) if t < 1.0 else
           BEAN0 if t < 1.3 else _lerp(BEAN0, BEAN0 + (0, 0, 37.5), (t - 1.3) / 0.5) if t < 1.8 else
           _lerp(BEAN0 + (0, 0, 37.5), over, (t - 1.8) / 1.2) if t < 3.0 else over)
    gap = 13.0 if t < 1.0 else _lerp([13.0], [2.0], (t - 1.0) / 0.3)[0] if t < 3.2 else \
        _lerp([2.0], [13.0], (t - 3.2) / 0.2)[0]
    wrist = tip + (0, -5, 12)
    tools = {"port0": ToolSeen(np.asarray(tip, float), wrist, float(gap))}
    beans = []
    if t < 1.3:
        beans.append(BeanSeen(1, BEAN0.copy()))
    elif t < 3.3:
        if bean_seen_held:
            beans.append(BeanSeen(1, np.asarray(tip, float)))
    elif landing == "seen" and t >= 3.35:
        beans.append(BeanSeen(2, np.array([to[0], to[1], 3.5])))
    return tools, beans


def run(script, seconds=6.0, task=None):
    task = task or BeanTask(CFG)
    events = []
    for i in range(int(seconds * FPS)):
        t = i / FPS
        tools, beans = script(t)
        events += task.update(t, tools, beans)
    return events + task.finish(seconds), task


def kinds(events):
    return [(e.kind, e.tool) for e in events]


def test_a_bean_carried_to_a_cup_and_hidden_by_its_wall_is_placed():
    events, _ = run(transfer)
    assert kinds(events) == [("picked_up", "port0"), ("placed", "port0")]
    pick, place = events
    assert abs(pick.t_s - 1.2) < 0.15 and pick.cup is None
    assert abs(place.t_s - 3.3) < 0.15 and place.cup == 0 and not place.seen
    assert place.confirmed_s > place.t_s


def test_a_bean_seen_lying_in_the_cup_is_placed_seen():
    events, _ = run(lambda t: transfer(t, landing="seen"))
    assert kinds(events) == [("picked_up", "port0"), ("placed", "port0")]
    assert events[1].seen and events[1].cup == 0 and events[1].confirmed_s < 3.3 + CFG.settle_s


def test_a_bean_let_go_away_from_the_cups_is_dropped():
    seen, _ = run(lambda t: transfer(t, to=(0.0, 40.0), landing="seen"))
    assert kinds(seen) == [("picked_up", "port0"), ("dropped", "port0")] and seen[1].seen
    lost, _ = run(lambda t: transfer(t, to=(0.0, 40.0), landing="hidden"))
    assert kinds(lost) == [("picked_up", "port0"), ("dropped", "port0")] and not lost[1].seen


def test_a_bean_hidden_between_the_jaws_is_still_picked_up_and_placed():
    events, _ = run(lambda t: transfer(t, bean_seen_held=False))
    assert kinds(events) == [("picked_up", "port0"), ("placed", "port0")]


def test_beans_lying_in_a_cup_make_no_placement():
    # a bean that lies in cup 0 all along, and a tool passing over it with closed jaws
    def script(t):
        tip = _lerp((20, 30, 30), (80, 30, 6), t / 3)
        return {"port0": ToolSeen(tip, tip + (0, -5, 12), 2.0)}, [BeanSeen(7, CUP0.copy())]
    events, _ = run(script)
    assert events == []


def test_a_grasp_that_does_not_lift_the_bean_is_no_event():
    def script(t):
        tip = BEAN0 if t < 2.0 else _lerp(BEAN0, BEAN0 + (40, 30, 40), t - 2.0)
        gap = 2.0 if 0.5 < t < 3.5 else 13.0
        return {"port0": ToolSeen(np.asarray(tip, float), tip + (0, -5, 12), gap)}, [BeanSeen(1, BEAN0.copy())]
    events, _ = run(script)
    assert events == []


def test_a_bean_already_in_the_jaws_at_the_start_is_placed_not_picked_up():
    events, _ = run(lambda t: transfer(t + 2.0))
    assert kinds(events) == [("placed", "port0")]


def test_the_tracker_s_held_position_is_no_evidence():
    # the bean vanishes when let go over cup 0 and the tracker holds its last position (in the air)
    def script(t):
        tools, beans = transfer(t)
        if 3.3 <= t < 3.6:
            beans = [BeanSeen(1, np.array([55.0, 30.0, 40.0]), held=True)]
        return tools, beans
    events, _ = run(script)
    assert kinds(events) == [("picked_up", "port0"), ("placed", "port0")]


def test_a_tool_lost_holding_the_bean_and_back_open_is_a_lost_transfer():
    def script(t):
        tools, beans = transfer(t)
        if 3.0 <= t < 3.6:                  # out of view over the cup until after it opened
            return {}, []
        return tools, beans
    events, _ = run(script)
    assert kinds(events) == [("picked_up", "port0"), ("lost", "port0")]
    assert events[1].cup == 0 and not events[1].seen and abs(events[1].t_s - 2.97) < 0.05
