"""The control key under abuse: real Zenoh sessions on loopback (a free port, scouting off), the
fake array with the oracle detector, the real renderer. A bad message is refused and counted,
and the views keep coming."""
from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import pytest
import zenoh
from pydantic import ValidationError

from appliance.config import parse_config
from appliance.config import Render as RenderConfig
from appliance.config import Viewpoint
from appliance.config.models import Zenoh
from appliance.errors import ConfigError, ControlRefused
from appliance.logs import Throttled
from appliance.pipeline.build import build_rig, viewpoint_bounds
from appliance.pipeline.loop import Pipeline
from appliance.publish.control import ControlGate
from appliance.publish.publisher import Publisher, open_session
from appliance.publish.schema import ControlMessage
from appliance.reconstruct.reconstructor import Reconstruction
from appliance.render.novel import NovelViews
from appliance.sim.clip import render_clip
from loopback import free_port, wait_until

BAD = {   # raw JSON, as a display (or an attacker) would send it
    "nan": '{"name": "side", "eye": [NaN, 0, 0]}',
    "1e309": '{"name": "side", "eye": [1e309, 0, 0]}',
    "infinity": '{"name": "side", "eye": [0, Infinity, 0]}',
    "-inf target": '{"name": "side", "eye": [0, 0, 100], "target": [-Infinity, 0, 0]}',
    "eye == target": '{"name": "side", "eye": [10, 20, 30], "target": [10, 20, 30]}',
    "fov 0": '{"name": "side", "eye": [0, 0, 100], "fov_deg": 0}',
    "fov 180": '{"name": "side", "eye": [0, 0, 100], "fov_deg": 180}',
    "huge": '{"name": "side", "eye": [1e300, 0, 0]}',
    "name with /": '{"name": "a/b", "eye": [0, 0, 100]}',
    "name with *": '{"name": "*", "eye": [0, 0, 100]}',
    "hidden name": '{"name": ".x", "eye": [0, 0, 100]}',
    "long name": json.dumps({"name": "n" * 33, "eye": [0, 0, 100]}),
    "overlay name": '{"name": "overlay-left0", "eye": [0, 0, 100]}',
    "string eye": '{"name": "side", "eye": ["0", "0", "x"]}',
    "two coordinates": '{"name": "side", "eye": [0, 0]}',
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_schema_refuses(case):
    with pytest.raises(ValidationError):
        ControlMessage.model_validate_json(BAD[case])


def test_schema_takes_a_sane_message():
    msg = ControlMessage.model_validate_json('{"name": "top-1.b", "eye": [0, -50, 300], "fov_deg": 40}')
    assert msg.eye == (0.0, -50.0, 300.0) and msg.target == (0.0, 0.0, 0.0)


def test_throttled_logs_once_per_interval_with_the_count(caplog):
    now = [0.0]
    t = Throttled(interval_s=10.0, clock=lambda: now[0])
    log = logging.getLogger("test.throttle")
    with caplog.at_level(logging.WARNING, "test.throttle"):
        for i in range(14):
            t.warning(log, "k", "refused %d", i)
        now[0] = 10.5
        t.warning(log, "k", "refused %d", 99)
        t.warning(log, "other", "other kind")
    assert [r.getMessage() for r in caplog.records] == [
        "refused 0", "refused 99 (and 13 more like it since the last such line)", "other kind"]


class FakeSample:
    """What ControlGate reads of a zenoh.Sample: unit tests of the rate without a session."""

    def __init__(self, payload: str, source: str = "a"):
        self.key_expr, self.kind = "easyvis/box0/control", zenoh.SampleKind.PUT
        self.payload = type("P", (), {"to_bytes": lambda _s: payload.encode()})()
        self.source_info = None
        self.timestamp = type("T", (), {"get_id": lambda _s: source})()


def test_gate_rate_limits_per_source_and_overall(caplog):
    now = [100.0]
    applied = []
    gate = ControlGate(applied.append, rate_hz=2.0, burst=3, clock=lambda: now[0])
    good = ControlMessage(name="top", eye=(0, 0, 300)).model_dump_json()
    with caplog.at_level(logging.WARNING, "appliance.publish.control"):
        out = [gate(FakeSample(good, "a")) for _ in range(10)]
    assert out == ["applied"] * 3 + ["rate_limited"] * 7
    assert gate(FakeSample(good, "b")) == "applied"          # another source has its own budget
    now[0] += 1.0                                             # 2/s: two more for a
    assert [gate(FakeSample(good, "a")) for _ in range(3)] == ["applied", "applied", "rate_limited"]
    assert gate.counts() == {"applied": 6, "invalid": 0, "refused": 0, "rate_limited": 8, "errors": 0}
    assert len([r for r in caplog.records if "over its rate" in r.getMessage()]) == 1
    # many sources together: 4 x the rate, 4 x the burst (12) at once, however many ids they claim
    gate = ControlGate(applied.append, rate_hz=2.0, burst=3, clock=lambda: now[0])
    outs = [gate(FakeSample(good, f"s{i}")) for i in range(40)]
    assert outs.count("applied") == 12


def test_gate_counts_refusals_and_handler_errors():
    def apply(msg):
        if msg.name == "full":
            raise ControlRefused("no room")
        if msg.name == "boom":
            raise RuntimeError("bug")

    gate = ControlGate(apply, rate_hz=100, burst=100)
    for name in ("ok", "full", "boom"):
        gate(FakeSample(ControlMessage(name=name, eye=(0, 0, 300)).model_dump_json()))
    gate(FakeSample(BAD["nan"]))
    gate(FakeSample("x" * 70_000))
    assert gate.counts() == {"applied": 1, "invalid": 2, "refused": 1, "rate_limited": 0, "errors": 1}


def test_novel_views_cap_bounds_and_a_camera_that_cannot_be_built(gl_ctx, caplog):
    side = Viewpoint(name="side", eye=(150.0, -170.0, 110.0))
    broken = Viewpoint(name="broken", eye=(10.0, 10.0, 10.0), target=(10.0, 10.0, 10.0))
    views = NovelViews(RenderConfig(viewpoints=[broken, side], max_viewpoints=3), ctx=gl_ctx,
                       bounds_mm=(np.full(3, -500.0), np.full(3, 500.0)))
    rec = Reconstruction((), (), float("nan"), 0)
    with caplog.at_level(logging.WARNING, "appliance.render.novel"):
        out = views.render(rec)
    assert [n for n, _ in out] == ["side"]                     # the other renders on
    assert [vp.name for vp in views.viewpoints] == ["side"]    # the broken one is dropped, said why
    assert "viewpoint 'broken' dropped: no camera can be built" in caplog.text
    assert views.set_viewpoint("top", (0, 0, 300), (0, 0, 0), 50) is True
    assert views.set_viewpoint("top", (0, 10, 300), (0, 0, 0), 50) is False        # moved
    with pytest.raises(ControlRefused, match="outside the box"):
        views.set_viewpoint("far", (0, 0, 900), (0, 0, 0), 50)
    with pytest.raises(ControlRefused, match="no camera can be built"):
        views.set_viewpoint("side", (1, 1, 1), (1, 1, 1), 50)
    assert views.set_viewpoint("third", (0, -300, 100), (0, 0, 0), 50) is True
    with pytest.raises(ControlRefused, match=r"already 3 viewpoints \(render.max_viewpoints = 3\)"):
        views.set_viewpoint("fourth", (0, 300, 100), (0, 0, 0), 50)
    assert [n for n, _ in views.render(rec)] == ["side", "top", "third"]


def test_config_caps_the_viewpoints_it_lists():
    vps = [{"name": f"v{i}", "eye": [0, -200, 100 + i]} for i in range(3)]
    with pytest.raises(ConfigError, match="3 viewpoints, more than max_viewpoints"):
        parse_config({"render": {"viewpoints": vps, "max_viewpoints": 2}})
    cfg = parse_config({"render": {"viewpoints": vps}})
    assert cfg.render.max_viewpoints == 4
    assert "refused" in type(cfg.render).model_fields["max_viewpoints"].description


def test_viewpoint_bounds_hold_the_rig_and_the_configured_views():
    cfg = parse_config({})
    lo, hi = viewpoint_bounds(cfg, build_rig(cfg))
    rig = build_rig(cfg)
    assert (lo <= rig.centers.min(axis=0)).all() and (hi >= rig.centers.max(axis=0)).all()
    assert (lo <= np.array(cfg.render.viewpoints[0].eye)).all()
    assert (hi - lo < 5000).all()                              # a box, not the world
    assert (hi - lo > 2 * cfg.render.viewpoint_margin_mm).all()


@pytest.fixture(scope="module")
def cfg():
    return parse_config({"detector": {"type": "oracle"},
                         "source": {"fake": {"clip_frames": 20, "fps": 20}},
                         "render": {"max_viewpoints": 3},
                         "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"], "prefix": "easyvis-ctl",
                                   "control_burst": 500, "control_rate_hz": 500},
                         "pipeline": {"warmup_frames": 2}})


@pytest.fixture(scope="module")
def clip(cfg):
    return render_clip(cfg)


@pytest.mark.slow
def test_bad_control_never_stops_the_views(cfg, clip, caplog):
    """The issue's cases on a running daemon: NaN / inf / 1e309 / eye == target, out of the box,
    and 200 new names beyond the cap; the JPEGs keep coming, and each refusal is counted."""
    p = Pipeline(cfg, clip=clip)
    base = f"{cfg.zenoh.prefix}/{cfg.box}"
    with Publisher(cfg.zenoh, cfg.box, status=p.status, on_control=p.on_control) as pub:
        p.publisher = pub
        runner = threading.Thread(target=p.run, kwargs={"duration_s": 9.0})
        runner.start()
        display = open_session(Zenoh(mode="client", listen=[], connect=list(cfg.zenoh.listen),
                                     prefix=cfg.zenoh.prefix))
        try:
            frames: list[tuple[float, str]] = []
            lock = threading.Lock()

            def on_view(s: zenoh.Sample) -> None:
                data = s.payload.to_bytes()
                if data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9":
                    with lock:
                        frames.append((time.monotonic(), str(s.key_expr).rsplit("/", 1)[1]))

            sub = display.declare_subscriber(f"{base}/view/**", on_view)
            assert p.first_done.wait(20)
            ctl = display.declare_publisher(f"{base}/control")
            assert wait_until(lambda: ctl.matching_status.matching)
            with caplog.at_level(logging.WARNING):
                t_bad = time.monotonic()
                for raw in BAD.values():
                    ctl.put(raw)
                ctl.put(json.dumps({"name": "far", "eye": [0, 0, 9000]}))        # out of the box
                for i in range(200):                                             # beyond the cap
                    ctl.put(json.dumps({"name": f"n{i}", "eye": [0, -250, 100 + i % 50]}))
                assert wait_until(lambda: sum(pub.control_counts().values()) == len(BAD) + 201)
                t_sent = time.monotonic()
                time.sleep(3.0)
            with lock:
                after = [name for t, name in frames if t > t_sent]
            counts = pub.control_counts()
            status = p.status()
            sub.undeclare()
        finally:
            display.close()
            runner.join()
    assert counts == {"applied": 2, "invalid": len(BAD), "refused": 199, "rate_limited": 0, "errors": 0}
    assert status.controls == counts                       # in stats and the status queryable too
    # the views kept coming: "side" at the loop's rate (20 frame sets/s, the render may degrade
    # to the first view), and never more view keys than max_viewpoints
    assert after.count("side") >= 20, f"{len(after)} JPEGs in 3 s after the bad messages"
    assert {name for _, name in frames} <= {"side", "n0", "n1"}
    assert [vp.name for vp in p.novel.viewpoints] == ["side", "n0", "n1"]
    assert p.errors == [] and p.novel.dropped == []
    # logged rate-limited: one line per kind of refusal, not one per message
    lines = [r.getMessage() for r in caplog.records if r.created >= t_bad - time.monotonic() + time.time()
             and r.name == "appliance.publish.control"]
    assert 1 <= len(lines) <= 3, lines
