"""``appliance bench display``: the display's transports measured in a real browser.

Per transport, for ``duration`` seconds, with a synthetic box (:mod:`.synthetic`, its own
process) or the real daemon (``appliance run``) publishing on loopback Zenoh, the gateway in
this process and headless chromium showing the views:

- glass to glass: capture -> the first animation frame that shows the frame (read from the
  synthetic box's barcode, the same way for both transports), median and p99, and beside it
  the box's own capture -> publish;
- for the WebSocket transport also the gateway's own account (its ack: capture -> drawn);
- frames shown per frame reaching the gateway, per view;
- CPU: the gateway's (this process, a core's share per stream) and the browser's.

The multipart MJPEG transport exists only here (``/bench/mjpeg``), to be compared: an
``<img>`` per view on a ``multipart/x-mixed-replace`` stream, newest-wins in the gateway the
same way (one slot per view, replaced frames dropped) with the socket's drain as the only
flow control, since an ``<img>`` says nothing back.
"""
from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from aiohttp import web

from appliance.config import parse_config
from appliance.display.hub import Frame
from appliance.display.main import gateway_for, serve
from appliance.display.synthetic import CYCLE
from appliance.errors import ApplianceError

BOUNDARY = "easyvisframe"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Quiet:
    """A text stream that swallows what the gateway prints (its address line)."""

    def write(self, _):
        pass

    def flush(self):
        pass


def _serve_in_thread(gcfg, gw):
    """The gateway served on a free loopback port from a thread of its own: (port, loop, stop, thread);
    ``loop.call_soon_threadsafe(stop.set)`` ends it."""
    port = _free_port()
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    th = threading.Thread(target=loop.run_until_complete, daemon=True,
                          args=(serve(gcfg, gw, "127.0.0.1", port, out=_Quiet(), stop=stop),))
    th.start()
    return port, loop, stop, th


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(q * len(v)))]


def _cpu_s(pids: list[int]) -> float:
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])        # utime, stime
        except (OSError, IndexError, ValueError):
            pass
    return total / tick


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            out.append(c)
            todo.append(c)
    return out


class Recorder:
    """Listens to the hub like a browser does: every frame that reaches the gateway, by view."""

    def __init__(self) -> None:
        self.frames: dict[str, list[Frame]] = {}
        self.count = 0

    def on_frame(self, frame: Frame) -> None:
        self.frames.setdefault(frame.view, []).append(frame)
        self.count += 1

    def on_message(self, box, msg) -> None:
        pass

    def on_connected(self) -> None:
        pass


class MjpegStreams:
    """``/bench/mjpeg?box=&view=``: one multipart stream per <img>, newest-wins per stream."""

    def __init__(self, hub) -> None:
        self.hub = hub
        self.sent = 0
        self.dropped = 0
        self.sent_at: list[tuple[str, int, float]] = []      # (view, seq, wall) as written

    async def handle(self, request: web.Request) -> web.StreamResponse:
        box, view = request.query.get("box", "box0"), request.query.get("view", "side")
        resp = web.StreamResponse(headers={"Content-Type": f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                                           "Cache-Control": "no-store"})
        await resp.prepare(request)
        slot: list[Frame] = []
        wake = asyncio.Event()
        streams = self

        class Listener:
            def on_frame(self, f: Frame) -> None:
                if f.box == box and f.view == view:
                    if slot:
                        streams.dropped += 1
                        slot.clear()
                    slot.append(f)
                    wake.set()

            def on_message(self, *_):
                pass

            def on_connected(self):
                pass

        lst = Listener()
        self.hub.listeners.add(lst)
        self.hub.watch(box)
        try:
            await resp.write(f"--{BOUNDARY}\r\n".encode())
            while True:
                await wake.wait()
                wake.clear()
                if not slot:
                    continue
                f = slot.pop()
                # the boundary right after the part: the browser shows a part once the next boundary comes
                await resp.write(f"Content-Type: image/jpeg\r\nContent-Length: {len(f.jpeg)}\r\n\r\n".encode()
                                 + f.jpeg + f"\r\n--{BOUNDARY}\r\n".encode())
                self.sent += 1
                self.sent_at.append((view, f.meta.seq if f.meta else -1, time.time()))
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self.hub.listeners.discard(lst)
            self.hub.unwatch(box)
        return resp


@dataclass
class Result:
    transport: str
    seconds: float
    views: int
    reached: int = 0                       # frames that reached the gateway
    shown: int = 0                         # distinct frames the page showed
    glass_ms: list[float] = field(default_factory=list)
    publish_ms: list[float] = field(default_factory=list)
    ack_glass_ms: list[float] = field(default_factory=list)
    ack_browser_ms: list[float] = field(default_factory=list)
    dropped: int = 0
    gateway_cpu: float = 0.0               # cores
    browser_cpu: float = 0.0

    def row(self) -> dict:
        def ms(v):
            return None if not v else round(statistics.median(v), 1)

        def p99(v):
            x = _pct(v, 0.99)
            return None if x is None else round(x, 1)
        return {"transport": self.transport, "seconds": round(self.seconds, 1), "views": self.views,
                "shown_per_reached": round(self.shown / self.reached, 3) if self.reached else None,
                "shown": self.shown, "reached": self.reached, "dropped_in_gateway": self.dropped,
                "glass_ms_median": ms(self.glass_ms), "glass_ms_p99": p99(self.glass_ms),
                "capture_to_publish_ms_median": ms(self.publish_ms), "capture_to_publish_ms_p99": p99(self.publish_ms),
                "ack_glass_ms_median": ms(self.ack_glass_ms), "ack_glass_ms_p99": p99(self.ack_glass_ms),
                "ack_gateway_to_drawn_ms_median": ms(self.ack_browser_ms),
                "gateway_cpu_per_stream": round(self.gateway_cpu / max(1, self.views), 3),
                "gateway_cpu": round(self.gateway_cpu, 3), "browser_cpu": round(self.browser_cpu, 3)}


def _browser(user_dir: str):
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise ApplianceError("bench display needs selenium (the [test] extra: pip install '.[test]')") from None
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not (chromium and driver):
        raise ApplianceError("bench display needs Debian's chromium and chromium-driver: "
                             "apt-get install chromium chromium-driver")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1400,1000",
                f"--user-data-dir={user_dir}"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=opts)


def _match(seen: list, views: list[str], frames: dict[str, list[Frame]], mono_to_wall: float) -> list[float]:
    """Glass to glass (ms) of each barcode the page saw: the newest frame of that view with that
    barcode that reached the gateway before the page showed it."""
    out = []
    for i, k, t_ms in seen:
        fs = frames.get(views[i], [])
        t = t_ms / 1e3
        best = None
        for f in reversed(fs):
            if f.meta is not None and f.meta.seq % CYCLE == k and f.rx_wall <= t + 0.001:
                best = f
                break
        if best is not None:
            out.append((t - (best.meta.capture_ns / 1e9 + mono_to_wall)) * 1e3)
    return out


def bench(transports: tuple[str, ...] = ("ws", "mjpeg"), duration: float = 10.0,
          views: int = 5, source: str = "synthetic", warmup: float = 2.0, log=print) -> list[dict]:
    """Run the comparison; one row (a dict) per transport."""
    zport = _free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    prefix = "easyvis-bench"
    tmp = tempfile.mkdtemp(prefix="easyvis-bench-display-")
    rows: list[dict] = []
    if source != "synthetic":
        raise ApplianceError(f"--source {source!r}: only the synthetic box is benched here (it carries the "
                             f"barcode the page reads)")
    box = subprocess.Popen([sys.executable, "-m", "appliance.display.synthetic", "--listen", endpoint, "--box",
                            "box0", "--prefix", prefix, "--views", str(views)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    box.stdout.readline()
    gcfg = parse_config({"box": "box0", "zenoh": {"listen": [endpoint], "prefix": prefix}})
    gw = gateway_for(gcfg, env={})
    rec = Recorder()
    gw.hub.listeners.add(rec)
    mjpeg = MjpegStreams(gw.hub)
    app_factory = gw.app

    def app_with_mjpeg():
        app = app_factory()
        app.router.add_get("/bench/mjpeg", mjpeg.handle)
        return app
    gw.app = app_with_mjpeg
    port, loop, stop, th = _serve_in_thread(gcfg, gw)
    driver = _browser(str(Path(tmp) / "chromium"))
    names = ["side", *[f"cam{i}" for i in range(1, views)]][:views]
    mono_to_wall = time.time() - time.monotonic()
    try:
        for tr in transports:
            driver.get(f"http://127.0.0.1:{port}/static/bench.html?transport={tr}&views={','.join(names)}")
            time.sleep(warmup)
            rec.frames.clear()
            count0, m0 = rec.count, gw.metrics
            m0.reset()
            dropped0 = mjpeg.dropped
            browser_pids = _descendants(driver.service.process.pid)
            cpu0, bcpu0, t0 = time.process_time(), _cpu_s(browser_pids), time.monotonic()
            driver.execute_script("bench.seen.length = 0; bench.shown.fill(0);")
            time.sleep(duration)
            seen = driver.execute_script("return bench.seen.slice();")
            secs = time.monotonic() - t0
            r = Result(tr, secs, views, reached=rec.count - count0, shown=len(seen))
            r.gateway_cpu = (time.process_time() - cpu0) / secs
            r.browser_cpu = (_cpu_s(browser_pids) - bcpu0) / secs
            r.glass_ms = _match(seen, names, rec.frames, mono_to_wall)
            r.publish_ms = [(f.meta.publish_ns - f.meta.capture_ns) / 1e6 for fs in rec.frames.values()
                            for f in fs if f.meta is not None]
            if tr == "ws":
                r.ack_glass_ms, r.ack_browser_ms = list(gw.metrics.glass_ms), list(gw.metrics.browser_ms)
                r.dropped = gw.metrics.dropped
            else:
                r.dropped = mjpeg.dropped - dropped0
            rows.append(r.row())
            log(json.dumps(rows[-1]))
            driver.get("about:blank")
            time.sleep(0.5)
    finally:
        driver.quit()
        loop.call_soon_threadsafe(stop.set)
        th.join(10)
        box.terminate()
        box.wait(10)
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


class StatsLog:
    """The box's stats messages as they reach the gateway (fps per second)."""

    def __init__(self) -> None:
        self.fps: list[float] = []
        self.latency_ms: list[float] = []

    def on_frame(self, _frame) -> None:
        pass

    def on_message(self, _box, msg) -> None:
        if msg["type"] == "stats" and msg["fps"] is not None:
            self.fps.append(msg["fps"])
            self.latency_ms.append(msg["latency_ms"])

    def on_connected(self) -> None:
        pass


def bench_daemon(config: Path, duration: float = 15.0, warmup: float = 3.0, log=print) -> list[dict]:
    """The real daemon (``appliance run`` on ``config``, its Zenoh moved to a free loopback port):
    its rate and CPU alone, then with the gateway and the display page in chromium; the page's
    glass to glass from the gateway's acks against the daemon's capture -> publish."""
    import tomllib

    import tomli_w

    zport = _free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    data = tomllib.loads(Path(config).read_text())
    data["zenoh"] = {**data.get("zenoh", {}), "mode": "peer", "listen": [endpoint], "connect": [],
                     "prefix": "easyvis-bench"}
    tmp = tempfile.mkdtemp(prefix="easyvis-bench-daemon-")
    # beside the original: its relative paths (../models/...) are relative to its folder
    cfg_path = Path(config).resolve().parent / f".bench-display-{os.getpid()}.toml"
    cfg_path.write_text(tomli_w.dumps(data))
    daemon = subprocess.Popen([str(Path(sys.executable).with_name("appliance")), "run", "--config", str(cfg_path),
                               "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    gcfg = parse_config(data, cfg_path)
    box = gcfg.box
    gw = gateway_for(gcfg, env={})
    rec, stats = Recorder(), StatsLog()
    gw.hub.listeners.update((rec, stats))
    port, loop, stop, th = _serve_in_thread(gcfg, gw)
    driver = None
    rows = []
    try:
        end = time.monotonic() + 300           # the first start renders the simulated clip
        while not stats.fps and time.monotonic() < end:
            if daemon.poll() is not None:
                raise ApplianceError(f"appliance run exited: {daemon.stderr.read()[-2000:]}")
            time.sleep(0.2)
        time.sleep(warmup)

        def phase(name: str, page: bool) -> dict:
            stats.fps.clear()
            stats.latency_ms.clear()
            gw.metrics.reset()
            n0 = rec.count
            shown0 = driver.execute_script("let n = 0; for (const t of easyvis.tiles.values()) n += t.frames; "
                                           "return n;") if page else 0
            pids = [daemon.pid]
            bpids = _descendants(driver.service.process.pid) if driver else []
            d0, b0, g0, t0 = _cpu_s(pids), _cpu_s(bpids), time.process_time(), time.monotonic()
            time.sleep(duration)
            secs = time.monotonic() - t0
            shown = (driver.execute_script("let n = 0; for (const t of easyvis.tiles.values()) n += t.frames; "
                                           "return n;") - shown0) if page else 0
            m = gw.metrics
            row = {"phase": name, "seconds": round(secs, 1),
                   "daemon_fps_median": round(statistics.median(stats.fps), 1) if stats.fps else None,
                   "daemon_latency_ms_median": round(statistics.median(stats.latency_ms), 1) if stats.fps else None,
                   "daemon_cpu": round((_cpu_s(pids) - d0) / secs, 3),
                   "gateway_cpu": round((time.process_time() - g0) / secs, 3),
                   "browser_cpu": round((_cpu_s(bpids) - b0) / secs, 3) if page else 0.0}
            if page:
                glass, pub, br = list(m.glass_ms), list(m.publish_ms), list(m.browser_ms)
                row.update({"reached": rec.count - n0, "shown": shown,
                            "shown_per_reached": round(shown / max(1, rec.count - n0), 3),
                            "dropped_in_gateway": m.dropped,
                            "glass_ms_median": round(statistics.median(glass), 1) if glass else None,
                            "glass_ms_p99": round(_pct(glass, 0.99), 1) if glass else None,
                            "capture_to_publish_ms_median": round(statistics.median(pub), 1) if pub else None,
                            "capture_to_publish_ms_p99": round(_pct(pub, 0.99), 1) if pub else None,
                            "gateway_to_drawn_ms_median": round(statistics.median(br), 1) if br else None})
            log(json.dumps(row))
            return row

        driver = _browser(str(Path(tmp) / "chromium"))
        rows.append(phase("daemon alone (gateway idle, no page)", page=False))
        driver.get(f"http://127.0.0.1:{port}/?box={box}")
        time.sleep(warmup)
        rows.append(phase("daemon + display page (ws)", page=True))
        driver.get("about:blank")
        time.sleep(1.0)
        rows.append(phase("daemon alone again", page=False))
    finally:
        if driver is not None:
            driver.quit()
        loop.call_soon_threadsafe(stop.set)
        th.join(10)
        daemon.terminate()
        try:
            daemon.wait(20)
        except subprocess.TimeoutExpired:
            daemon.kill()
        cfg_path.unlink(missing_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
    return rows
