"""The display gateway without a browser: what it accepts from one, newest-wins, who may do what.

The gateway runs for real (aiohttp on loopback, its own thread and loop) against the daemon's
real Publisher on loopback Zenoh (scouting off); the browser side is an aiohttp client.
"""
from __future__ import annotations

import asyncio
import json
import math
import threading
import time

import aiohttp
import pytest

from appliance.config import parse_config
from appliance.config.display import Display
from appliance.display.access import OPERATOR, VIEWER, Access
from appliance.display.main import gateway_for, serve
from appliance.display.orbit import MAX_DISTANCE_MM, MIN_DISTANCE_MM, MIN_ELEVATION_DEG, Orbit
from appliance.display.protocol import (MAX_MESSAGE_BYTES, Ack, Orbit as OrbitMsg, ProtocolError, pack_frame,
                                        parse_client, pose_digest, unpack_frame)
from appliance.display.synthetic import SyntheticBox
from appliance.errors import ConfigError
from appliance.publish.schema import PoseMessage, ToolPose
from loopback import free_port

PREFIX = "easyvis-dp"
OPERATOR_TOKEN = "operator-token-2"


# -- messages --------------------------------------------------------------------------------

@pytest.mark.parametrize("text, error", [
    ('{"type": "orbit", "box": "box0", "view": "side", "d_azimuth_deg": NaN}', "NaN is not a number JSON allows"),
    ('{"type": "zoom", "box": "box0", "view": "side", "factor": Infinity}', "Infinity is not a number"),
    ('{"type": "zoom", "box": "box0", "view": "side", "factor": 1e999}', "zoom: factor: must be a finite number"),
    ('{"type": "orbit", "box": "box0", "view": "side", "d_azimuth_deg": 1000}', "orbit: d_azimuth_deg: Input should "
                                                                                "be less than or equal to 180"),
    ('{"type": "orbit", "box": "box0", "view": "side", "d_azimuth_deg": "3"}', "orbit: d_azimuth_deg: Input should "
                                                                               "be a valid number"),
    ('{"type": "zoom", "box": "box0", "view": "side", "factor": 0}', "zoom: factor: Input should be greater than 0.2"),
    ('{"type": "orbit", "box": "../etc", "view": "side"}', "orbit: box: String should match pattern"),
    ('{"type": "orbit", "box": "box0", "view": "si*de"}', "orbit: view: String should match pattern"),
    ('{"type": "orbit", "box": "box0", "view": "side", "eye": [0, 0, 0]}', "orbit: eye: unknown key"),
    ('{"type": "launch"}', '"type" must be one of hello, watch, auth, ack, orbit, zoom, reset (got "launch")'),
    ('{"box": "box0"}', '"type" must be one of'),
    ('[1, 2]', "a message is one JSON object"),
    ('"hello"', "a message is one JSON object"),
    ('{"type": "ack", "id": -1}', "ack: id: Input should be greater than or equal to 0"),
    ('{"type": "ack", "id": 1', "not JSON: Expecting"),
    ('[' * 5000 + ']' * 5000, "refused: at most"),
    ('x' * (MAX_MESSAGE_BYTES + 1), f"message of {MAX_MESSAGE_BYTES + 1} bytes refused"),
])
def test_hostile_messages_are_refused_with_a_clear_error(text, error):
    with pytest.raises(ProtocolError) as exc:
        parse_client(text)
    assert error in str(exc.value)
    assert "Traceback" not in str(exc.value) and "pydantic" not in str(exc.value)


def test_deep_nesting_within_the_size_limit_is_refused():
    with pytest.raises(ProtocolError, match="nested too deeply|one JSON object"):
        parse_client('[' * 1000 + ']' * 1000)


def test_good_messages_parse():
    assert parse_client('{"type": "ack", "id": 7, "draw_ms": 2.5}') == Ack(type="ack", id=7, draw_ms=2.5)
    m = parse_client('{"type": "orbit", "box": "box0", "view": "side", "d_azimuth_deg": -3.5}')
    assert isinstance(m, OrbitMsg) and m.d_azimuth_deg == -3.5 and m.d_elevation_deg == 0


def test_frame_packing_round_trips():
    head, jpeg = unpack_frame(pack_frame({"id": 3, "view": "side"}, b"\xff\xd8abc\xff\xd9"))
    assert head == {"id": 3, "view": "side"} and jpeg == b"\xff\xd8abc\xff\xd9"


def test_pose_digest_is_what_a_trainee_reads():
    tool = ToolPose(track_id=4, keypoints_mm=[[0, 0, 22.0], None, [0, 0, 40], None], views_used=[[]] * 4,
                    bpe_px=[None] * 4, shaft_direction=None, jaw_angle_deg=None)
    d = pose_digest(PoseMessage(box="b", seq=1, capture_ns=0, tools=[tool], beans=[]), floor_z_mm=2.0)
    # one tip seen: its height; no second tip: no gap; no jaw angle: none (shown as a dash)
    assert d["tools"] == [{"track_id": 4, "jaw_opening_deg": None, "tip_height_mm": 20.0, "tip_gap_mm": None,
                           "held": False}]


# -- the viewpoint ---------------------------------------------------------------------------

def test_orbit_stays_above_the_floor_and_within_reach():
    o = Orbit.from_eye((150.0, -170.0, 110.0), (0.0, 15.0, 5.0))
    assert all(math.isclose(a, b, abs_tol=0.01) for a, b in zip(o.eye, (150.0, -170.0, 110.0)))
    low = o.orbit(0, -500)
    assert low.elevation_deg == MIN_ELEVATION_DEG and low.eye[2] > 5.0
    assert o.zoom(1e-6).distance_mm == MIN_DISTANCE_MM and o.zoom(1e6).distance_mm == MAX_DISTANCE_MM
    turned = o.orbit(90, 0)
    assert math.isclose(turned.distance_mm, o.distance_mm) and math.isclose(turned.eye[2], o.eye[2])
    assert -180 <= o.orbit(170, 0).orbit(170, 0).azimuth_deg < 180


# -- config and roles ------------------------------------------------------------------------

def test_display_config_errors_say_what_to_do():
    with pytest.raises(ConfigError, match=r"display.host: Value error, 'box0.local' is not an IP address"):
        parse_config({"display": {"host": "box0.local"}})
    with pytest.raises(ConfigError, match="display.operator_token: Value error, a token needs at least 8"):
        parse_config({"display": {"operator_token": "1234"}})
    with pytest.raises(ConfigError, match="tls_certificate and tls_private_key go together"):
        parse_config({"display": {"tls_certificate": "cert.pem"}})
    with pytest.raises(ConfigError, match="display.passwd: unknown key; allowed here: connect, control_rate_hz"):
        parse_config({"display": {"passwd": "x"}})
    assert Display().host == "127.0.0.1"


def test_tokens_from_config_or_credentials_directory(tmp_path):
    assert Access.from_config(Display(), env={}).role("") == VIEWER        # default: anyone views, nobody operates
    assert Access.from_config(Display(), env={}).role("anything") == VIEWER
    (tmp_path / "display-operator-token").write_text("from-systemd-1\n")
    (tmp_path / "display-viewer-token").write_text("viewers-only-1")
    a = Access.from_config(Display(), env={"CREDENTIALS_DIRECTORY": str(tmp_path)})
    assert a.role("from-systemd-1") == OPERATOR and a.role("viewers-only-1") == VIEWER and a.role("") is None
    assert Access.from_config(Display(operator_token="in-the-config"),
                              env={"CREDENTIALS_DIRECTORY": str(tmp_path)}).role("in-the-config") == OPERATOR
    (tmp_path / "display-operator-token").write_text("short")
    with pytest.raises(ConfigError, match="display-operator-token has 5 characters; give at least 8"):
        Access.from_config(Display(), env={"CREDENTIALS_DIRECTORY": str(tmp_path)})


# -- a running gateway -----------------------------------------------------------------------

class Running:
    """The gateway on a free port in a thread of its own (``serve`` as ``appliance display`` runs it)."""

    def __init__(self, zenoh_port: int, **display) -> None:
        cfg = parse_config({"box": "box0", "zenoh": {"listen": [f"tcp/127.0.0.1:{zenoh_port}"], "prefix": PREFIX},
                            "display": {"operator_token": OPERATOR_TOKEN, **display}})
        self.gw = gateway_for(cfg, env={})
        self.port = free_port()
        self.loop = asyncio.new_event_loop()
        self._stop = asyncio.Event()
        self.log = []

        class Out:
            def write(_, text):
                self.log.append(text)

            def flush(_):
                pass
        self.thread = threading.Thread(target=self.loop.run_until_complete, daemon=True,
                                       args=(serve(cfg, self.gw, "127.0.0.1", self.port, out=Out(), stop=self._stop),))
        self.thread.start()
        assert _wait(lambda: self.log, 5)
        self.url = f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10)


def _wait(pred, timeout: float):
    end = time.monotonic() + timeout
    while not pred() and time.monotonic() < end:
        time.sleep(0.02)
    return pred()


@pytest.fixture(scope="module")
def running():
    port = free_port()
    box = SyntheticBox(f"tcp/127.0.0.1:{port}", "box0", prefix=PREFIX, views=2, width=160, height=120)
    box.start()
    gw = Running(port)
    yield gw, box
    gw.stop()
    box.stop.set()


async def _session(url: str, hello: dict | None = None, **kw):
    s = aiohttp.ClientSession()
    ws = await s.ws_connect(f"{url}/ws", **kw)
    if hello is not None:
        await ws.send_str(json.dumps({"type": "hello", **hello}))
    return s, ws


async def _collect(ws, seconds: float, ack: bool = True) -> tuple[list[dict], list[dict]]:
    """(frame headers, JSON messages) received within ``seconds``; acks every frame if ``ack``."""
    heads, texts = [], []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            m = await ws.receive(timeout=left)
        except asyncio.TimeoutError:
            break
        if m.type == aiohttp.WSMsgType.BINARY:
            head, jpeg = unpack_frame(m.data)
            assert jpeg[:2] == b"\xff\xd8"
            heads.append(head)
            if ack:
                await ws.send_str(json.dumps({"type": "ack", "id": head["id"], "draw_ms": 1.0}))
        elif m.type == aiohttp.WSMsgType.TEXT:
            texts.append(json.loads(m.data))
        else:
            texts.append({"type": "closed", "code": ws.close_code})
            break
    return heads, texts


def test_bad_input_gets_clear_errors_and_the_connection_goes_on(running):
    gw, _ = running

    async def go():
        s, ws = await _session(gw.url, {"box": "box0"})
        try:
            for text in ['{"type": "orbit", "box": "box0", "view": "side", "d_azimuth_deg": NaN}', "not json",
                         '{"type": "orbit", "box": "box0", "view": "side", "d_azimuth_deg": 5}',
                         '{"type": "auth", "token": "wrong-token"}']:
                await ws.send_str(text)
            await ws.send_bytes(b"\x00" * 10)
            heads, texts = await _collect(ws, 1.5)
        finally:
            await s.close()
        return heads, texts

    heads, texts = asyncio.run(go())
    errors = [t["error"] for t in texts if t["type"] == "error"]
    assert errors == ["NaN is not a number JSON allows: send finite numbers",
                      "not JSON: Expecting value at character 0",
                      "orbit: a viewer cannot move the viewpoint; the operator token lets you",
                      "wrong operator token",
                      "binary messages are not accepted: send JSON text"]
    assert len(heads) > 20, "frames stopped after the bad messages"
    kinds = {t["type"] for t in texts}
    assert {"hello", "views", "pose", "box"} <= kinds


def test_refusals_close_with_a_reason(running):
    gw, _ = running

    async def go():
        out = {}
        s, ws = await _session(gw.url, None)
        await ws.send_str('{"type": "orbit", "box": "box0", "view": "side"}')
        out["no hello"] = await _collect(ws, 2)
        await s.close()
        s, ws = await _session(gw.url, {"box": "box0"})
        for _ in range(5):
            await ws.send_str('{"type": "auth", "token": "guessing-1"}')
        out["guessing"] = await _collect(ws, 5, ack=False)
        await s.close()
        async with aiohttp.ClientSession() as s:
            with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                await s.ws_connect(f"{gw.url}/ws", headers={"Origin": "http://evil.example"})
            out["origin"] = exc.value.status
            r = await s.get(f"{gw.url}/", headers={"Host": "evil.example:80"})
            out["rebinding"] = (r.status, await r.text())
            r = await s.get(f"{gw.url}/healthz")
            out["health"] = await r.json()
        return out

    out = asyncio.run(go())
    texts = out["no hello"][1]
    assert texts[0]["error"] == "the first message must be a hello, not 'orbit'" and texts[-1]["type"] == "closed"
    texts = out["guessing"][1]
    assert [t["error"] for t in texts if t["type"] == "error"].count("wrong operator token") == 5
    assert texts[-1] == {"type": "closed", "code": 4401}
    assert out["origin"] == 403
    assert out["rebinding"][0] == 421 and "answers only to 127.0.0.1 or localhost" in out["rebinding"][1]
    assert out["health"]["zenoh"] is True and out["health"]["boxes"] == {"box0": True}


def test_a_viewer_token_keeps_strangers_out(running):
    _, box = running
    gw = Running(box_port(box), viewer_token="viewers-token-1")
    try:
        async def go():
            s, ws = await _session(gw.url, {"box": "box0"})
            refused = await _collect(ws, 2)
            await s.close()
            s, ws = await _session(gw.url, {"box": "box0", "token": "viewers-token-1"})
            welcome = await _collect(ws, 1)
            await s.close()
            return refused, welcome
        refused, welcome = asyncio.run(go())
    finally:
        gw.stop()
    assert refused[1][0]["error"].startswith("this display needs a viewer token")
    assert refused[1][-1] == {"type": "closed", "code": 4401} and not refused[0]
    assert welcome[1][0]["role"] == "viewer" and len(welcome[0]) > 5


def box_port(box: SyntheticBox) -> int:
    return int(box.listen.rsplit(":", 1)[1])


def test_a_slow_browser_gets_the_newest_frame_not_a_backlog(running):
    """A page that does not acknowledge gets one frame per view, then (after it does) the newest."""
    gw, box = running

    async def go():
        s, ws = await _session(gw.url, {"box": "box0", "views": ["side"]})
        try:
            stalled, _ = await _collect(ws, 0.8, ack=False)      # 24 frames published meanwhile
            published = box._seq
            await ws.send_str(json.dumps({"type": "ack", "id": stalled[-1]["id"]}))
            after, _ = await _collect(ws, 0.3)
        finally:
            await s.close()
        return stalled, published, after

    dropped0 = gw.gw.metrics.dropped
    stalled, published, after = asyncio.run(go())
    assert len(stalled) == 1 and stalled[0]["view"] == "side"
    assert after and after[0]["seq"] >= published - 2, (after[0]["seq"], published)   # the newest, not the next
    assert after[0]["dropped"] >= 15                     # the frames it skipped are counted, not queued
    assert gw.gw.metrics.dropped - dropped0 >= 15


def test_operator_moves_are_paced_and_bounded(running):
    gw, box = running

    async def go():
        s, ws = await _session(gw.url, {"box": "box0", "token": OPERATOR_TOKEN})
        try:
            _, first = await _collect(ws, 0.3)
            for _ in range(100):                            # a browser gone mad: 100 moves at once
                await ws.send_str(json.dumps({"type": "orbit", "box": "box0", "view": "side",
                                              "d_azimuth_deg": 1, "d_elevation_deg": -5}))
            _, texts = await _collect(ws, 1.0)
        finally:
            await s.close()
        return first, texts

    n0 = len(box.controls)
    first, texts = asyncio.run(go())
    assert first[0]["type"] == "hello" and first[0]["role"] == "operator"
    time.sleep(0.3)
    got = box.controls[n0:]
    assert 1 <= len(got) <= 3, len(got)                  # 8 a second at most: the newest move wins
    last = got[-1]
    assert last.name == "side" and math.dist(last.eye, last.target) > 60
    o = Orbit.from_eye(last.eye, last.target)
    assert math.isclose(o.elevation_deg, MIN_ELEVATION_DEG, abs_tol=0.1)   # 100 x -5 deg: held at the floor
    vp = [t for t in texts if t["type"] == "viewpoint"]
    assert vp and vp[-1]["eye"] == list(last.eye)


def test_the_gateway_starts_before_the_daemon_and_stops_without_it(tmp_path):
    """Boot order in a room is not ours to choose: no daemon yet, the page says so; SIGTERM still stops it."""
    import re
    import signal
    import subprocess
    import sys
    from pathlib import Path

    cfg = tmp_path / "box.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\nprefix = "{PREFIX}"\n')
    proc = subprocess.Popen([str(Path(sys.executable).with_name("appliance")), "display", "--config", str(cfg),
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = re.search(r"(http://127\.0\.0\.1:\d+)/", proc.stdout.readline()).group(1)

        async def go():
            async with aiohttp.ClientSession() as s:
                health = await (await s.get(f"{url}/healthz")).json()
            s, ws = await _session(url, {"box": "box0"})
            _, texts = await _collect(ws, 0.5)
            await s.close()
            return health, texts
        health, texts = asyncio.run(go())
        assert health == {"zenoh": False, "browsers": 0, "boxes": {},
                          "sessions": {"received": 0, "shown": 0, "invalid": 0, "superseded": 0}}
        assert texts[0]["type"] == "hello" and texts[0]["zenoh"] is False
        assert {"type": "box", "box": "box0", "alive": False, "since": 0} in texts
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    err = proc.stderr.read()
    assert rc == 0 and "Traceback" not in err, err


def test_each_page_counts_as_a_display_of_its_box(running):
    """The daemon (and doctor) count ``<p>/<box>/display/<id>`` tokens: one per page watching the box
    (with none, Publisher.displays() says 1 when anything subscribes: the gateway's pose subscriber)."""
    gw, box = running
    before = box.pub.displays()
    assert before <= 1

    async def go():
        pages = [await _session(gw.url, {"box": "box0"}) for _ in range(2)]
        await asyncio.sleep(0.5)
        during = box.pub.displays()
        for s, _ in pages:
            await s.close()
        await asyncio.sleep(0.5)
        return during
    during = asyncio.run(go())
    assert during == 2
    assert _wait(lambda: box.pub.displays() == before, 2.0)


def test_tls_serves_wss_and_a_bad_key_is_a_clear_error(tmp_path, running):
    import shutil
    import ssl
    import subprocess

    from appliance.display.server import tls_context

    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1", "-days", "1", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True)
    _, box = running
    gw = Running(box_port(box), tls_certificate=str(cert), tls_private_key=str(key))
    try:
        async def go():
            ctx = ssl.create_default_context(cafile=str(cert))
            async with aiohttp.ClientSession() as s:
                async with s.ws_connect(f"wss://127.0.0.1:{gw.port}/ws", ssl=ctx) as ws:
                    await ws.send_str(json.dumps({"type": "hello", "box": "box0"}))
                    return await _collect(ws, 1.0)
        heads, texts = asyncio.run(go())
    finally:
        gw.stop()
    assert texts[0]["type"] == "hello" and len(heads) > 5
    assert "https://127.0.0.1:" in gw.log[0]
    with pytest.raises(ConfigError, match="do not load"):
        tls_context(Display(tls_certificate=str(cert), tls_private_key=str(cert)), lambda p: p)
    with pytest.raises(ConfigError, match="does not exist; give the PEM files' paths"):
        tls_context(Display(tls_certificate=str(tmp_path / "nope.pem"), tls_private_key=str(key)), lambda p: p)
