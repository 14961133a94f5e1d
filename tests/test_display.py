"""appliance display in a real browser: Debian's chromium driven by selenium, the gateway as
`appliance display`, a synthetic box (the daemon's Publisher) on loopback Zenoh, scouting off.

Screenshots go to $EASYVIS_SCREENSHOTS, else to pytest's base temp folder (the path is printed).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")
webdriver = pytest.importorskip("selenium.webdriver")

from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.actions.wheel_input import ScrollOrigin  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402

from appliance.config.models import Zenoh  # noqa: E402
from appliance.publish.publisher import open_session  # noqa: E402
from appliance.publish.schema import ControlMessage  # noqa: E402
from loopback import free_port, wait_until
from test_display_session import session  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
APPLIANCE = Path(sys.executable).with_name("appliance")
CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
PREFIX = "easyvis-dt"
OPERATOR = "operator-token-1"

pytestmark = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER),
                                reason="needs Debian's chromium and chromium-driver (apt)")


def wait_for(pred, timeout: float, step: float = 0.05):
    end = time.monotonic() + timeout
    while True:
        value = pred()
        if value or time.monotonic() > end:
            return value
        time.sleep(step)


class Box:
    """A synthetic box in its own process: start, kill (SIGKILL: no goodbye), start again."""

    def __init__(self, name: str, *, listen: str | None = None, connect: str | None = None, views: int = 2):
        self.name, self.listen, self.connect, self.views = name, listen, connect, views
        self.proc: subprocess.Popen | None = None

    def start(self) -> Box:
        where = ["--listen", self.listen] if self.listen else ["--connect", self.connect]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "appliance.display.synthetic", *where, "--box", self.name, "--prefix", PREFIX,
             "--views", str(self.views), "--size", "320", "240", "--fps", "30"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert "synthetic box" in self.proc.stdout.readline()
        return self

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)


class Gateway:
    """`appliance display` on a free port; ``url`` is what it prints."""

    def __init__(self, tmp: Path, zenoh_endpoint: str, name: str = "gw"):
        self.config = tmp / f"{name}.toml"
        self.config.write_text(
            f'box = "box0"\n[zenoh]\nlisten = ["{zenoh_endpoint}"]\nprefix = "{PREFIX}"\n'
            f'[display]\noperator_token = "{OPERATOR}"\nno_signal_ms = 600\n')
        self.log = tmp / f"{name}.log"
        self.proc = subprocess.Popen([str(APPLIANCE), "display", "--config", str(self.config), "--port", "0"], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=self.log.open("w"), text=True)
        line = self.proc.stdout.readline()
        m = re.search(r"(http://127\.0\.0\.1:\d+)/", line)
        assert m, f"no address in {line!r}; log: {self.log.read_text()}"
        self.base = m.group(1)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=10) == 0, self.log.read_text()
        assert "Traceback" not in self.log.read_text(), self.log.read_text()


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    d = Path(os.environ.get("EASYVIS_SCREENSHOTS") or tmp_path_factory.getbasetemp() / "display-screenshots")
    d.mkdir(parents=True, exist_ok=True)
    print(f"screenshots in {d}")
    return d


@pytest.fixture(scope="module")
def zport() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture(scope="module")
def box(zport):
    b = Box("box0", listen=zport).start()
    yield b
    b.kill()


@pytest.fixture(scope="module")
def gateway(tmp_path_factory, zport, box):
    gw = Gateway(tmp_path_factory.mktemp("display"), zport)
    yield gw
    gw.stop()


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1280,960",
                f"--user-data-dir={tmp_path_factory.mktemp('chromium')}"):
        opts.add_argument(arg)
    d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    d.set_script_timeout(10)
    yield d
    d.quit()


@pytest.fixture
def controls(zport):
    """ControlMessages that reach ``<p>/box0/control`` on Zenoh, seen from another client session."""
    got: list[ControlMessage] = []
    s = open_session(Zenoh(mode="client", listen=[], connect=[zport], prefix=PREFIX))
    s.declare_subscriber(f"{PREFIX}/box0/control",
                         lambda sample: got.append(ControlMessage.model_validate_json(sample.payload.to_bytes())))
    yield got
    s.close()


def js(d, expr: str):
    return d.execute_script(f"return {expr};")


def frames(d, view: str = "side") -> int:
    return js(d, f"easyvis.tiles.get('{view}') ? easyvis.tiles.get('{view}').frames : 0")


def canvas_digest(d, view: str = "side") -> str:
    return js(d, f"""(() => {{ const c = easyvis.tiles.get('{view}').canvas;
        const px = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let h = 0; for (let i = 0; i < px.length; i += 97) h = (h * 31 + px[i]) >>> 0; return String(h); }})()""")


def no_signal_text(d, view: str = "side") -> str | None:
    return js(d, f"(() => {{ const t = easyvis.tiles.get('{view}'); return t && !t.ns.hidden ? t.ns.textContent : null; }})()")


def open_page(d, url: str, view: str = "side") -> None:
    d.get(url)
    assert wait_for(lambda: frames(d, view) > 3, 10), f"no frames painted at {url}"


def test_live_frames_pose_numbers_and_health(driver, gateway, shots):
    open_page(driver, f"{gateway.base}/?box=box0")
    n0, t0 = frames(driver), time.monotonic()
    digests = set()
    while time.monotonic() - t0 < 5.0:
        digests.add(canvas_digest(driver))
        time.sleep(0.25)
    changes = frames(driver) - n0
    # the bar: the image changes at least 50 times in 5 s (30 fps published)
    assert changes >= 50, f"{changes} frames painted in 5 s"
    assert len(digests) >= 10, f"the canvas showed only {len(digests)} different images in 5 s"
    assert sorted(js(driver, "[...easyvis.tiles.keys()]")) == ["cam1", "side"]

    # the pose panel is redrawn with every pose: read it in one go
    tool = js(driver, "(() => { const t = document.querySelector('#pose .tool'); "
                      "return t && {text: t.textContent, jaw: t.dataset.jaw, height: t.dataset.height}; })()")
    # what appliance/display/synthetic.py publishes: jaws 23.4 deg, tips at z 12.5 / 13.5 mm, 4.12 mm apart
    assert tool["jaw"] == "23.4" and tool["height"] == "13", tool
    assert "jaws open 23.4°" in tool["text"] and "tip 13.0 mm above the floor" in tool["text"], tool
    assert "tips 4.1 mm apart" in tool["text"], tool
    health = driver.find_element(By.ID, "health").text
    m = re.search(r"box0 · ([\d.]+) frame sets/s · latency 1 ms \(p99 2\) · missing views: none · "
                  r"BPE 0\.85 px · degrade L0", health)
    assert m, health
    assert 20 <= float(m.group(1)) <= 32, health          # the box's own rate, from its stats
    assert js(driver, "easyvis.role") == "viewer"
    driver.save_screenshot(str(shots / "grid.png"))


def test_no_signal_within_1s_and_back_after_restart(driver, gateway, box, shots):
    open_page(driver, f"{gateway.base}/?box=box0&view=side")
    assert js(driver, "document.body.classList.contains('single')")
    assert no_signal_text(driver) is None
    box.kill()
    t_kill = time.monotonic()
    text = wait_for(lambda: no_signal_text(driver), 3.0, step=0.02)
    waited = time.monotonic() - t_kill
    assert text and re.fullmatch(r"NO SIGNAL since \d\d:\d\d:\d\d", text), text
    assert waited <= 1.0, f"'no signal' after {waited:.2f} s"
    assert wait_for(lambda: "not running" in driver.find_element(By.ID, "health").text, 2.0)
    driver.save_screenshot(str(shots / "no-signal.png"))
    n = frames(driver)
    time.sleep(0.5)
    assert frames(driver) == n, "frames painted while the box was down"

    box.start()
    t_start = time.monotonic()
    assert wait_for(lambda: no_signal_text(driver) is None and frames(driver) > n + 5, 5.0), \
        f"not live again 5 s after the restart: {no_signal_text(driver)}"
    print(f"no signal after {waited:.2f} s; live again {time.monotonic() - t_start:.2f} s after the restart")
    health = lambda: driver.find_element(By.ID, "health").text  # noqa: E731
    assert wait_for(lambda: health().startswith("box0 · ") and "frame sets/s" in health(), 5.0), health()


def drag(d, view: str = "side", dx: int = 120, steps: int = 12) -> None:
    canvas = d.find_element(By.CSS_SELECTOR, f'figure[data-view="{view}"] canvas')
    chain = ActionChains(d, duration=20).move_to_element(canvas).click_and_hold()
    for _ in range(steps):
        chain.move_by_offset(dx // steps, -2)
    chain.release().perform()


def test_viewer_cannot_move_the_viewpoint_operator_can(driver, gateway, controls, shots):
    open_page(driver, f"{gateway.base}/?box=box0")
    drag(driver)
    driver.execute_script("easyvis.ws.send(JSON.stringify({type: 'orbit', box: 'box0', view: 'side', "
                          "d_azimuth_deg: 10}))")
    assert wait_for(lambda: js(driver, "easyvis.lastError"), 2.0) == \
        "orbit: a viewer cannot move the viewpoint; the operator token lets you"
    time.sleep(0.5)
    assert controls == [], "a viewer's drag reached the daemon"

    open_page(driver, f"{gateway.base}/?box=box0&as=operator#token={OPERATOR}")   # a new query: a reload
    assert wait_for(lambda: js(driver, "easyvis.role") == "operator", 3.0)
    assert "#token" not in driver.current_url          # the token does not stay in the address bar
    t0 = time.monotonic()
    drag(driver, dx=240, steps=24)
    assert wait_for(lambda: len(controls) >= 2, 3.0), controls
    sent_s = time.monotonic() - t0
    time.sleep(0.3)
    # paced by the gateway: at most display.control_rate_hz (8) a second, whatever the page sends
    assert len(controls) <= 8 * (time.monotonic() - t0) + 2, (len(controls), sent_s)
    first, last = controls[0], controls[-1]
    for c in controls:
        assert c.name == "side" and c.target == (0.0, 15.0, 5.0) and c.fov_deg == 60.0
        assert all(math.isfinite(v) for v in c.eye)
        r = math.dist(c.eye, c.target)
        assert 60 <= r <= 1500 and c.eye[2] > c.target[2], c.eye    # above the target, within reach
    start_az = math.degrees(math.atan2(-170 - 15, 150))
    last_az = math.degrees(math.atan2(last.eye[1] - 15, last.eye[0]))
    assert abs(last_az - start_az) > 20, (first.eye, last.eye)      # a 240 px drag turns it

    n = len(controls)
    canvas = driver.find_element(By.CSS_SELECTOR, 'figure[data-view="side"] canvas')
    ActionChains(driver).scroll_from_origin(ScrollOrigin.from_element(canvas), 0, 300).perform()
    assert wait_for(lambda: len(controls) > n, 2.0)
    assert math.dist(controls[-1].eye, controls[-1].target) > math.dist(last.eye, last.target) * 1.2
    assert wait_for(lambda: "mm," in driver.find_element(By.CSS_SELECTOR, 'figure[data-view="side"] '
                                                                           'figcaption').text, 2.0)
    driver.save_screenshot(str(shots / "operator.png"))


@pytest.fixture
def two_boxes(tmp_path):
    """A Zenoh router (as an operating room's network has), two boxes and a gateway through it."""
    port = free_port()
    router = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}}})))
    ep = f"tcp/127.0.0.1:{port}"
    boxes = [Box(name, connect=ep, views=1).start() for name in ("box0", "box1")]
    gw = Gateway(tmp_path, ep, name="gw2")
    yield gw
    gw.stop()
    for b in boxes:
        b.kill()
    router.close()


def test_two_boxes_listed_each_view_from_its_own_box(driver, two_boxes, shots):
    driver.get(f"{two_boxes.base}/")
    listed = wait_for(lambda: sorted(js(driver, "[...document.querySelectorAll('#chooser-list a')]"
                                                ".map(a => a.textContent)")) or None, 5.0)
    assert listed == ["box0", "box1"]
    driver.save_screenshot(str(shots / "boxes.png"))
    pixels = {}
    for name in ("box0", "box1"):
        open_page(driver, f"{two_boxes.base}/?box={name}")
        assert js(driver, "easyvis.tiles.get('side').box") == name
        assert js(driver, "document.querySelector('nav a.current').dataset.box") == name
        # the red channel is tinted by the box's name: each page shows its own box's frames
        pixels[name] = js(driver, "Array.from(easyvis.tiles.get('side').canvas.getContext('2d')"
                                  ".getImageData(5, 120, 1, 1).data)")
    assert abs(pixels["box0"][0] - pixels["box1"][0]) > 20, pixels


def session_counts(gw: Gateway) -> dict:
    with urllib.request.urlopen(f"{gw.base}/healthz", timeout=5) as r:
        return json.load(r)["sessions"]


def test_score_panel_shows_the_running_session_and_no_session_otherwise(driver, gateway, zport, shots):
    """SessionMessages as the daemon puts them (appliance/publish/publisher.py publish_session), from
    another client session on loopback; hostile ones are counted at /healthz and never shown."""
    open_page(driver, f"{gateway.base}/?box=box0")
    panel = lambda: driver.find_element(By.ID, "session").text  # noqa: E731
    assert panel() == "no session"
    s = open_session(Zenoh(mode="client", listen=[], connect=[zport], prefix=PREFIX))
    try:
        pub = s.declare_publisher(f"{PREFIX}/box0/session", encoding=zenoh.Encoding.APPLICATION_JSON)
        pub.put(session().model_dump_json())
        assert wait_until(lambda: "placed 2" in panel(), 5.0), panel()
        assert panel() == ("Session: A. Trainee · bean-drop · 1:05 · placed 2 · dropped 1\n"
                           "path port0 312 mm · port1 280 mm"), panel()
        assert js(driver, "document.getElementById('session').dataset.state") == "running"
        driver.save_screenshot(str(shots / "session.png"))

        before = session_counts(gateway)
        good = session(beans_placed=7).model_dump_json()
        for n, bad in enumerate([good[:-1] + ', "x": 1}', good.replace('"elapsed_s":65.43', '"elapsed_s":NaN'),
                                 "not json"], start=1):
            pub.put(bad)
            assert wait_until(lambda: session_counts(gateway)["invalid"] == before["invalid"] + n, 5.0, step=0.1), \
                session_counts(gateway)
        time.sleep(0.3)
        assert "placed 2" in panel() and "placed 7" not in panel(), panel()

        pub.put(session(state="stopped", elapsed_s=130.0, beans_placed=3, placements=3).model_dump_json())
        assert wait_until(lambda: panel().startswith("no session"), 5.0), panel()
        assert panel() == "no session · last: A. Trainee · bean-drop · 2:10 · placed 3 · dropped 1", panel()
        counts = session_counts(gateway)
        assert counts["shown"] == before["shown"] + 1 and counts["invalid"] == before["invalid"] + 3, counts
    finally:
        s.close()
    frames_before = frames(driver)
    time.sleep(0.5)
    assert frames(driver) > frames_before, "the views stopped while sessions came in"
