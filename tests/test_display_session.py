"""The display's session relay without a network: what it lets through, what it drops and counts.

The hub is real but never opened; samples go in where Zenoh's callback hands them to the
loop. tests/test_display.py runs the same path end to end: Zenoh on loopback, the gateway,
the page in chromium.
"""
from __future__ import annotations

import asyncio
import json
import time

import pytest
import zenoh

from appliance.config.models import Zenoh
from appliance.display.hub import Hub
from appliance.display.session_feed import CHECK_INTERVAL_S, MAX_SESSION_BYTES, SessionFeed, session_digest
from appliance.publish.schema import SessionMessage, ToolMetrics

PREFIX = "easyvis-ds"


def tool(name: str, path_mm: float, placed: int = 1, dropped: int = 0) -> ToolMetrics:
    return ToolMetrics(tool=name, samples=900, time_in_view_s=30.0, time_out_of_view_s=0.0, path_length_mm=path_mm,
                       mean_speed_mm_s=10.0, peak_speed_mm_s=80.0, idle_time_s=3.0, depth_path_mm=40.0,
                       working_volume_cm3=120.0, transfers=placed + dropped, economy_of_motion=0.8,
                       path_per_bean_mm=None, normalised_jerk=None, placed=placed, dropped=dropped)


def session(state: str = "running", **kw) -> SessionMessage:
    fields = dict(box="box0", state=state, session_id="20260101-093000-A-Trainee-bean-drop", trainee="A. Trainee",
                  task="bean-drop", started_utc="2026-01-01T09:30:00+00:00", elapsed_s=65.43, beans_placed=2,
                  placements=2, drops=1, drops_out_of_view=0, last_placement_s=50.0, events=[],
                  tools=[tool("port0", 312.44, 2, 1), tool("port1", 280.0, 0, 0)], lowpass_hz=3.0)
    return SessionMessage(**{**fields, **kw})


def test_digest_is_the_panel_and_nothing_more():
    d = session_digest(session(trainee="T" * 500, events=[]))
    assert d == {"type": "session", "box": "box0", "state": "running",
                 "session_id": "20260101-093000-A-Trainee-bean-drop", "trainee": "T" * 64, "task": "bean-drop",
                 "elapsed_s": 65.4, "beans_placed": 2, "placements": 2, "drops": 1, "lost": 0, "note": "",
                 "tools": [{"tool": "port0", "path_length_mm": 312.4, "placed": 2, "dropped": 1},
                           {"tool": "port1", "path_length_mm": 280.0, "placed": 0, "dropped": 0}]}
    json.dumps(d, allow_nan=False)          # what the page's JSON.parse takes


@pytest.mark.parametrize("bad", [dict(elapsed_s=float("nan")), dict(elapsed_s=-1.0), dict(drops=-3),
                                 dict(placements=10**12), dict(tools=[tool("port0", float("inf"))])])
def test_numbers_no_daemon_sends_are_refused(bad):
    with pytest.raises(ValueError):
        session_digest(session(**bad))


class Listener:
    def __init__(self):
        self.got: list[dict] = []

    def on_connected(self):
        pass

    def on_frame(self, _frame):
        pass

    def on_message(self, box, msg):
        if msg["type"] == "session":
            self.got.append(msg)


def test_relay_validates_coalesces_and_forgets_a_dead_box():
    hub = Hub(Zenoh(mode="client", listen=[], connect=["tcp/127.0.0.1:9"], prefix=PREFIX))
    feed = SessionFeed(hub)
    page = Listener()
    hub.listeners.add(page)
    key = f"{PREFIX}/box0/session"
    put = zenoh.SampleKind.PUT

    def sample(payload, k=key, kind=put):
        feed._on_sample(k, kind, payload if isinstance(payload, bytes) else payload.encode(), None, 0, time.time())

    async def settle():
        await asyncio.sleep(CHECK_INTERVAL_S + 0.05)

    async def go():
        sample(session().model_dump_json())
        await settle()
        assert [m["beans_placed"] for m in page.got] == [2]
        assert hub.boxes["box0"].session["trainee"] == "A. Trainee"      # kept for a page that opens later

        raw = json.loads(session(beans_placed=7).model_dump_json())
        hostile = [json.dumps({**raw, "x": 1}),                                   # unknown key
                   json.dumps({**raw, "elapsed_s": "soon"}),                      # not a number
                   session(beans_placed=9).model_dump_json().replace('"elapsed_s":65.43', '"elapsed_s":NaN'),
                   "not json", b"\xff\xfe", "{}", "[" * 10_000]
        for text in hostile:
            sample(text)
            await settle()
        sample(" " * (MAX_SESSION_BYTES + 1))
        sample(session().model_dump_json(), k=f"{PREFIX}/../session")
        sample(session().model_dump_json(), kind=zenoh.SampleKind.DELETE)
        await settle()
        assert feed.counts["invalid"] == len(hostile) + 3, feed.counts
        assert [m["beans_placed"] for m in page.got] == [2], "an invalid message reached the page"

        # a burst: only the newest is checked and sent, the rest are counted superseded
        for n in range(5):
            sample(session(beans_placed=10 + n, placements=10 + n).model_dump_json())
        await settle()
        assert page.got[-1]["beans_placed"] == 14 and len(page.got) == 2
        assert feed.counts["superseded"] == 4

        sample(session(box="spoofed", state="stopped").model_dump_json())
        await settle()
        assert page.got[-1]["state"] == "stopped" and page.got[-1]["box"] == "box0"   # the key's box

        st = hub.box("box0")
        st.alive = False
        hub.broadcast("box0", {"type": "boxes", "boxes": [], "changed": "box0"})
        assert page.got[-1] == {"type": "session", "box": "box0", "state": "none"} and st.session is None

    asyncio.run(go())
