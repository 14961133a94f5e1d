"""An operating room as config/or-router.json5 describes it, on 127.0.0.1: `appliance router`,
two daemons (box0, box1: the fake array, the oracle detector) and displays, all clients of the
router over mutual TLS with the certificates `appliance certs` makes. The display sees both
boxes' poses; its access control lets each box publish only under its own keys and only an
operator move a viewpoint."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from appliance.config.models import Zenoh
from appliance.config.security import ZenohTls
from appliance.errors import ConfigError
from appliance.publish.publisher import open_session
from appliance.publish.schema import ControlMessage
from appliance.tools.certs import issue, make_ca
from appliance.tools.router import load
from loopback import free_port, listening, wait_until

REPO = Path(__file__).resolve().parents[1]
ROUTER_FILE = REPO / "config" / "or-router.json5"


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    """The router's file and the site's certificates beside it (tls/), as installed."""
    d = tmp_path_factory.mktemp("room")
    tls = d / "tls"
    make_ca(tls)
    issue(tls, "router", "or-router")
    for box in ("box0", "box1"):
        issue(tls, "box", box)
    for display in ("display-op", "viewer", "stranger"):
        issue(tls, "display", display)
    shutil.copy(ROUTER_FILE, d / "or-router.json5")
    return d


def _tls(room: Path, who: str) -> ZenohTls:
    t = room / "tls"
    return ZenohTls(ca=str(t / "ca.pem"), cert=str(t / f"{who}.pem"), key=str(t / f"{who}.key"))


def _client(room: Path, port: int, who: str) -> Zenoh:
    return Zenoh(mode="client", listen=[], connect=[f"tls/localhost:{port}"], tls=_tls(room, who))


def _box_config(room: Path, port: int, box: str) -> Path:
    t = room / "tls"
    p = room / f"{box}.toml"
    p.write_text(f"""box = "{box}"
[source.fake]
clip_frames = 20
fps = 15.0
[detector]
type = "oracle"
[zenoh]
mode = "client"
listen = []
connect = ["tls/localhost:{port}"]
[zenoh.tls]
ca = "{t / 'ca.pem'}"
cert = "{t / f'{box}.pem'}"
key = "{t / f'{box}.key'}"
""")
    return p


def _spawn(*args: str) -> subprocess.Popen:
    env = dict(os.environ)
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "JOURNAL_STREAM"):
        env.pop(k, None)
    return subprocess.Popen([sys.executable, "-m", "appliance.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


def test_the_shipped_router_file_is_checked(room, tmp_path):
    conf, eps = load(room / "or-router.json5")
    assert eps == ["tls/0.0.0.0:7447"]
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == str(room / "tls" / "ca.pem")
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    open_file = tmp_path / "open.json5"
    open_file.write_text('{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    with pytest.raises(ConfigError, match=r"listens on tcp/0.0.0.0:7447 without TLS"):
        load(open_file)
    load(open_file, insecure=True)
    peer = tmp_path / "peer.json5"
    peer.write_text('{ mode: "peer" }')
    with pytest.raises(ConfigError, match=r"mode is 'peer'; this is the router's config"):
        load(peer)
    with pytest.raises(ConfigError, match=r"alone.json5: transport.link.tls.root_ca_certificate: .*tls/ca.pem \(from 'tls/ca.pem'\) "
                                         r"does not exist"):
        load(shutil.copy(ROUTER_FILE, tmp_path / "alone.json5"))


@pytest.mark.slow
def test_two_boxes_and_displays_through_the_router(room):
    port = free_port()
    router = _spawn("router", "--config", str(room / "or-router.json5"), "--listen", f"tls/127.0.0.1:{port}")
    procs = [router]
    opened = []
    try:
        assert wait_until(lambda: listening(port) or router.poll() is not None, 30), "router did not start"
        assert router.poll() is None, _stop(router)
        for box in ("box0", "box1"):
            procs.append(_spawn("run", "--config", str(_box_config(room, port, box)), "--quiet"))
        viewer = open_session(_client(room, port, "viewer"))
        opened.append(viewer)
        poses: dict[str, list[dict]] = {"box0": [], "box1": []}
        faked: list[str] = []

        def on_pose(sample):
            msg = json.loads(sample.payload.to_bytes())
            if "box" not in msg or msg.get("rogue"):
                faked.append(str(sample.key_expr))
                return
            poses[str(sample.key_expr).split("/")[1]].append(msg)

        viewer.declare_subscriber("easyvis/*/pose", on_pose)
        ok = wait_until(lambda: all(len(v) >= 5 for v in poses.values()) or
                        any(p.poll() is not None for p in procs), 180)
        dead = [(p.args, _stop(p)[-1500:]) for p in procs if p.poll() is not None]
        assert ok and not dead, dead
        for box, got in poses.items():
            assert {m["box"] for m in got} == {box}
            assert any(m["tools"] for m in got), f"{box}: no tool in its poses"
        # box1's certificate cannot publish under box0's keys, nor can an operator's; a node with
        # a site certificate that the router does not list gets nothing at all
        rogue_box = open_session(_client(room, port, "box1"))
        op = open_session(_client(room, port, "display-op"))
        stranger = open_session(_client(room, port, "stranger"))
        opened += [rogue_box, op, stranger]
        unlisted: list[str] = []
        stranger.declare_subscriber("easyvis/**", lambda s: unlisted.append(str(s.key_expr)))
        time.sleep(0.5)
        for s in (rogue_box, op):
            s.put("easyvis/box0/pose", json.dumps({"rogue": True}))
        # an operator moves box0's viewpoint; a viewer's move of box1's is dropped on the way
        viewer.put("easyvis/box1/control", ControlMessage(name="viewer", eye=(0, -150, 200)).model_dump_json())
        op.put("easyvis/box0/control", ControlMessage(name="op", eye=(0, -150, 200)).model_dump_json())

        def controls(box: str) -> dict:
            replies = [r for r in viewer.get(f"easyvis/{box}/status", timeout=3.0) if r.ok]
            return json.loads(replies[0].ok.payload.to_bytes())["controls"] if replies else {}

        assert wait_until(lambda: controls("box0").get("applied", 0) == 1, 10), controls("box0")
        assert sum(controls("box1").values()) == 0, controls("box1")
        time.sleep(0.5)
        assert not faked and not unlisted
    finally:
        for s in opened:
            s.close()
        errs = [_stop(p) for p in reversed(procs)]
    for err in errs:
        assert "Traceback" not in err, err[-3000:]

