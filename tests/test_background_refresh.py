"""A background capture asked of the running daemon (pipeline/background_refresh.py, the
background/capture queryable, `appliance background refresh`): the file swapped with its
predecessor kept, the tools masked from what the loop found, exact refusals; and `appliance
run` on the fake array over loopback drawing the new mesh without a restart."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import zenoh
from loopback import free_port, wait_until
from PIL import Image

from appliance.config import parse_config
from appliance.config.models import Zenoh
from appliance.errors import ConfigError, ControlRefused
from appliance.geometry.rig import Rig
from appliance.pipeline.background_refresh import BackgroundRefresh, install, tools_in_view
from appliance.publish.background import BackgroundQueries
from appliance.publish.publisher import open_session
from appliance.publish.schema import BackgroundRequest, BackgroundStatus
from appliance.reconstruct.background.views import tool_mask
from appliance.render.background_file import BackgroundFile
from appliance.service.daemon import status_line
from appliance.sim.rigs import sim_rig

REPO = Path(__file__).resolve().parents[1]
MAGENTA = (255, 0, 255)          # BGR: the first background, a colour the box has nowhere

# the daemon's exact replies to requests that are not valid BackgroundRequests
BAD = {
    '{"op": "background_capture", "colour": "red"}': "bad background request: colour: Extra inputs are not permitted",
    '{"frames": 0}': "bad background request: frames: Input should be greater than or equal to 1",
    '{"frames": 51}': "bad background request: frames: Input should be less than or equal to 50",
    '{"spacing_s": 11}': "bad background request: spacing_s: Input should be less than or equal to 10",
    '{"spacing_s": NaN}': "bad background request: spacing_s: Input should be a finite number",
    '{"op": "reboot"}': "bad background request: op: Input should be 'background_capture'",
    '{"frames": 3': "bad background request: (message): Invalid JSON: EOF while parsing an object at line 1 column 12",
}


def test_install_keeps_the_previous_file(tmp_path):
    """The new file renamed over the old; the old kept as .prev; the first time there is none."""
    path = tmp_path / "bg.glb"
    new = tmp_path / ".bg.new.glb"
    new.write_bytes(b"first")
    assert install(new, path) is None and path.read_bytes() == b"first" and not new.exists()
    new.write_bytes(b"second")
    prev = install(new, path)
    assert prev == tmp_path / "bg.glb.prev"
    assert path.read_bytes() == b"second" and prev.read_bytes() == b"first"
    new.write_bytes(b"third")
    install(new, path)
    assert path.read_bytes() == b"third" and prev.read_bytes() == b"second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bg.glb", "bg.glb.prev"]


class _Tool:
    def __init__(self, X):
        self.keypoints_mm = np.asarray(X, float)


class _Rec:
    def __init__(self, tools):
        self.tools = tools


def test_a_reconstructed_tool_is_masked_in_views_that_did_not_detect_it():
    """No detection in any view, one reconstructed grasper: every view that sees its head has a
    mask over the head and the shaft's band to the image's edge."""
    rig: Rig = sim_rig(["left"], 320, 240)
    head = np.array([[0.0, -5.0, 20.0], [0.0, 5.0, 20.0], [0.0, 0.0, 35.0], [0.0, 0.0, 60.0]])
    tools = tools_in_view(rig, [[] for _ in range(len(rig))], _Rec([_Tool(head)]))
    assert [len(t) for t in tools] == [1] * len(rig)
    uv = rig.project(head)
    for v, cam in enumerate(rig.cameras):
        m = tool_mask(tools[v], (240, 320), 5)
        for x, y in uv[v, :3]:
            if 0 <= x < 320 and 0 <= y < 240:
                assert m[int(y), int(x)]
        assert 0 < m.mean() < 0.5
    nothing = tools_in_view(rig, [[] for _ in range(len(rig))], _Rec([_Tool(np.full((4, 3), np.nan))]))
    assert nothing == [[] for _ in range(len(rig))]


class _NoSession:
    def declare_queryable(self, key, handler):
        return None


def test_bad_requests_get_exact_replies_and_a_refusal_says_why():
    started = []

    def start(req):
        if started:
            raise ControlRefused("a background capture is already running")
        started.append(req)
        return BackgroundStatus(state="collecting", frames_wanted=req.frames or 5)

    q = BackgroundQueries(_NoSession(), "p/box", start, rate_hz=100.0, burst=100)
    for raw, want in BAD.items():
        assert q.answer(raw.encode()) == ("invalid", want)
    assert q.answer(b"x" * 5000) == ("invalid", "bad background request: 5000 bytes, more than 4096")
    outcome, body = q.answer(b"")                                 # empty: the config's defaults
    assert outcome == "started" and json.loads(body)["state"] == "collecting"
    assert q.answer(b'{"frames": 3}') == ("refused", "background capture refused: a background capture is "
                                                     "already running")
    assert started[0].frames is None and started[0].tools_out is False
    slow = BackgroundQueries(_NoSession(), "p/box", start, rate_hz=0.001, burst=1)
    slow.answer(b"{}")
    assert slow.answer(b"{}") == ("rate_limited", "background capture refused: requests over the rate "
                                                  "(0.001/s, burst 1; zenoh.control_rate_hz)")


# -- the daemon -------------------------------------------------------------------------------

def _magenta_share(jpeg: bytes) -> float:
    im = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(int)
    return float(((im[..., 0] > 200) & (im[..., 1] < 70) & (im[..., 2] > 200)).mean())


def _first_background(path: Path) -> None:
    """A 2 m magenta square under the box: the side view is mostly magenta until a capture."""
    v = np.array([(-1000, -1000, -1), (1000, -1000, -1), (1000, 1000, -1), (-1000, 1000, -1)], float)
    uv = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], float)
    tex = Image.fromarray(np.full((8, 8, 3), MAGENTA[::-1], np.uint8))
    quad = trimesh.Trimesh(v, np.array([(0, 1, 2), (0, 2, 3)]), process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv, image=tex))
    path.write_bytes(quad.export(file_type="glb"))


def _connect(endpoint: str, daemon: subprocess.Popen, timeout_s: float = 60.0) -> zenoh.Session:
    """A client session to the daemon, once it listens (it renders its clip first)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(Zenoh(mode="client", listen=[], connect=[endpoint], prefix="easyvis-bgr"))
        except ConfigError:
            if time.monotonic() > end or daemon.poll() is not None:
                raise
            time.sleep(0.3)


def _ask(session: zenoh.Session, base: str, payload: str) -> tuple[str, str]:
    """One query on background/capture: ("ok", status JSON) or ("err", the daemon's sentence)."""
    for reply in session.get(f"{base}/background/capture", payload=payload, timeout=5.0):
        if reply.ok is not None:
            return "ok", reply.ok.payload.to_string()
        return "err", reply.err.payload.to_string()
    return "none", ""


def _status(session: zenoh.Session, base: str) -> dict:
    """The status queryable's answer as JSON ({} if none came; a stage's NaN median is null)."""
    for reply in session.get(f"{base}/status", timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


def test_the_running_daemon_captures_and_draws_a_new_background(tmp_path):
    """`appliance run` on the fake array; `appliance background refresh` asks for a capture; bad
    requests and a second one meanwhile get their exact refusals; the new mesh is drawn (the
    side view is no longer the magenta square), the file replaced with the old kept as .prev,
    and the daemon never stopped processing. About 12 s on 2 cores, one of them busy."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bg = tmp_path / "bg.glb"
    _first_background(bg)
    first = bg.read_bytes()
    cfg = tmp_path / "box.toml"
    cfg.write_text(f"""
[source.fake]
clip_frames = 20
fps = 15.0
[sim]
width = 320
height = 240
[detector]
type = "oracle"
[render]
background = "bg.glb"
[zenoh]
listen = ["{endpoint}"]
prefix = "easyvis-bgr"
[background]
frames = 3
spacing_s = 0.2
""")
    base = "easyvis-bgr/box0"
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "JOURNAL_STREAM")}
    daemon = subprocess.Popen([sys.executable, "-m", "appliance.cli", "run", "--config", str(cfg), "--quiet"],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    session = None
    try:
        session = _connect(endpoint, daemon)
        views: list[tuple[float, bytes]] = []
        lock = threading.Lock()

        def on_view(s: zenoh.Sample) -> None:
            with lock:
                views.append((time.monotonic(), s.payload.to_bytes()))

        session.declare_subscriber(f"{base}/view/side", on_view)
        assert wait_until(lambda: len(views) >= 3, timeout=60.0, step=0.1), "no views"
        with lock:
            before = _magenta_share(views[-1][1])
        assert before > 0.3

        for raw, want in BAD.items():
            assert _ask(session, base, raw) == ("err", want)

        cli = subprocess.Popen([sys.executable, "-m", "appliance.cli", "background", "refresh", "--config", str(cfg)],
                               cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert wait_until(lambda: _status(session, base).get("background") is not None, timeout=20.0, step=0.2)
        kind, text = _ask(session, base, "{}")
        assert kind == "err" and text.startswith("background capture refused: a background capture is "
                                                 "already running (")
        assert text.endswith("; wait for it to finish (status: background.state)")
        out, err = cli.communicate(timeout=120)
        assert cli.returncode == 0, err
        done_at = time.monotonic()
        status = _status(session, base)
        got = BackgroundStatus.model_validate(status["background"])
        assert got.state == "done" and got.refreshes == 1 and got.failures == 0, got
        assert f"drawn: {bg} (" in out and "collecting:" in out and "reconstructing:" in out
        assert got.triangles > 1000 and got.frames == 3 and got.path == str(bg)

        assert bg.read_bytes() != first and (tmp_path / "bg.glb.prev").read_bytes() == first
        assert sorted(p.name for p in tmp_path.iterdir()) == ["bg.glb", "bg.glb.prev", "box.toml"]
        assert trimesh.load(bg, force="mesh").visual.kind == "texture"

        # the render thread draws it: the views after it are the captured box, not the square
        assert wait_until(lambda: sum(t > done_at + 0.5 for t, _ in views) >= 3, timeout=20.0, step=0.1)
        with lock:
            after = [_magenta_share(j) for t, j in views if t > done_at + 0.5]
        assert max(after) < 0.02, after
        processed = status["frames_processed"]
        assert wait_until(lambda: _status(session, base)["frames_processed"] > processed + 10, timeout=10.0)
        assert daemon.poll() is None
    finally:
        if session is not None:
            session.close()
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
        _, log = daemon.communicate(timeout=30)
    assert daemon.returncode == 0, log[-3000:]
    assert "Traceback" not in log
    assert "background capture asked: 3 frame sets 0.2 s apart, the loop's tools masked, into " in log
    assert f"background capture drawn: {bg}, " in log and "at nice 19)" in log
    assert "WARNING appliance.publish.background: bad background request: colour: Extra inputs" in log


def test_status_line_says_a_capture_is_running():
    snap = {"fps": 29.5, "latency": {"median_ms": 40.0}, "degrade_level": 0, "frames_dropped": 3,
            "background": {"state": "reconstructing", "elapsed_s": 12.4}}
    assert status_line(snap, 5) == "29.5 frame sets/s, latency 40 ms, L0, dropped 3; BACKGROUND reconstructing (12 s)"
    snap["background"] = {"state": "done", "elapsed_s": 20.0}
    assert status_line(snap, 5) == "29.5 frame sets/s, latency 40 ms, L0, dropped 3"


def test_no_file_to_write_is_refused_and_no_frames_is_a_failure(tmp_path, monkeypatch):
    """render.background "sim" or not a .glb: refused, saying what to set. Asked while no frame set
    comes: failed in the status, with the reason, and the next request is taken."""
    rig = sim_rig(["left"], 320, 240)

    def refresh(background: str) -> BackgroundRefresh:
        cfg = parse_config({"render": {"background": background}, "background": {"frames": 3}})
        return BackgroundRefresh(cfg, rig, BackgroundFile(background, cfg.resolve), threading.Event())

    with pytest.raises(ControlRefused) as exc:
        refresh("sim").request(BackgroundRequest())
    assert str(exc.value) == ('render.background is "sim": there is no background file to refresh; set '
                              'render.background to a .glb file (`appliance background capture` writes the first one)')
    with pytest.raises(ControlRefused, match=r"render.background is bg.ply: a capture is written as GLB"):
        refresh("bg.ply").request(BackgroundRequest())
    monkeypatch.setattr("appliance.pipeline.background_refresh.COLLECT_GRACE_S", 0.3)
    r = refresh(str(tmp_path / "bg.glb"))
    assert r.status() is None
    first = r.request(BackgroundRequest(spacing_s=0))
    assert first.state == "collecting" and first.frames_wanted == 3 and first.path == str(tmp_path / "bg.glb")
    assert wait_until(lambda: r.status().state == "failed", timeout=5.0)
    s = r.status()
    assert s.text == ("background capture failed: only 0 of 3 frame sets came from the loop in 0 s: are the "
                      "views coming? (status: views_now, missing_now)")
    assert s.failures == 1 and s.refreshes == 0 and not (tmp_path / "bg.glb").exists()
    assert r.request(BackgroundRequest(frames=2, spacing_s=0)).state == "collecting"
    r.stop.set()
    r.close()
    assert r.status().state == "failed" and r.status().text == "background capture failed: the daemon is stopping"
