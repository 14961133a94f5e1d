"""The control key flooded: `appliance run` as its own process, then NaN / inf / 1e309 / eye == target
and N new viewpoint names on <p>/<box>/control; the views, the rate and the RSS before and after.

    .venv/bin/python bench/control_flood.py [-c config/box-5cam.toml] [--names 1000] [--unlimited]

The daemon listens on a free loopback port. One display session subscribes to <p>/<box>/view/**
and stats and counts whole JPEGs a second; after --window s it sends the bad messages and the
names as fast as it can (stamped with its Zenoh id, as `appliance watch` does), then watches for
--window s more. --unlimited raises zenoh.control_rate_hz and control_burst to 1000, so that the
names reach the viewpoint cap rather than the rate limit. Reported: JPEGs a second per view and
frame sets a second (the stats key) before and after, the daemon's RSS, its control counts, the
WARNING lines it wrote about control, and whether it is still running.
"""
from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import tomli_w
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.config.models import Zenoh  # noqa: E402
from appliance.publish.publisher import open_session  # noqa: E402

BAD = ['{"name": "side", "eye": [NaN, 0, 0]}', '{"name": "side", "eye": [1e309, 0, 0]}',
       '{"name": "side", "eye": [0, Infinity, 0]}',
       '{"name": "side", "eye": [10, 20, 30], "target": [10, 20, 30]}', "{not json"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def flood_config(base: Path, port: int, unlimited: bool) -> dict:
    data = tomllib.loads(base.read_text())
    here = base.resolve().parent
    det = data.setdefault("detector", {})
    for key in ("model", "head_model"):
        if det.get(key) and not Path(det[key]).is_absolute():
            det[key] = str((here / det[key]).resolve())
    z = {**data.get("zenoh", {}), "mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"], "connect": []}
    if unlimited:
        z.update(control_rate_hz=1000.0, control_burst=1000)
    data["zenoh"] = z
    return data


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--config", default=str(REPO / "config" / "box-5cam.toml"))
    ap.add_argument("--names", type=int, default=1000)
    ap.add_argument("--window", type=float, default=10.0)
    ap.add_argument("--unlimited", action="store_true")
    args = ap.parse_args()
    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="control-flood-"))
    cfg_path = tmp / "box.toml"
    cfg_path.write_text(tomli_w.dumps(flood_config(Path(args.config), port, args.unlimited)))
    daemon = subprocess.Popen([str(REPO / ".venv" / "bin" / "appliance"), "run", "-c", str(cfg_path), "--quiet"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stderr: list[str] = []
    threading.Thread(target=lambda: stderr.extend(daemon.stderr), daemon=True).start()
    prefix, box = "easyvis", tomllib.loads(cfg_path.read_text()).get("box", "box0")
    base = f"{prefix}/{box}"
    try:
        t_end = time.monotonic() + 120
        session = None
        while session is None and time.monotonic() < t_end:
            try:
                session = open_session(Zenoh(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
            except Exception:  # noqa: BLE001 - the daemon is still starting
                time.sleep(0.5)
        views: list[tuple[float, str]] = []
        stats: list[tuple[float, dict]] = []
        lock = threading.Lock()

        def on_view(s: zenoh.Sample) -> None:
            data = s.payload.to_bytes()
            if data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9":
                with lock:
                    views.append((time.monotonic(), str(s.key_expr).rsplit("/", 1)[1]))

        session.declare_subscriber(f"{base}/view/**", on_view)
        session.declare_subscriber(f"{base}/stats", lambda s: stats.append(
            (time.monotonic(), json.loads(s.payload.to_bytes()))))
        while not views and time.monotonic() < t_end:
            time.sleep(0.1)
        time.sleep(2.0)                                 # past the first frames
        t0 = time.monotonic()
        rss0 = rss_mb(daemon.pid)
        time.sleep(args.window)
        t1 = time.monotonic()
        ctl = session.declare_publisher(f"{base}/control")
        for raw in BAD:
            ctl.put(raw, timestamp=session.new_timestamp())
        for i in range(args.names):
            ctl.put(json.dumps({"name": f"n{i}", "eye": [0, -250, 100 + i % 50]}),
                    timestamp=session.new_timestamp())
        t_sent = time.monotonic()
        time.sleep(args.window)
        t2 = time.monotonic()
        rss1 = rss_mb(daemon.pid)
        alive = daemon.poll() is None

        def rate(a: float, b: float) -> dict[str, float]:
            with lock:
                names = [n for t, n in views if a <= t < b]
            return {n: round(names.count(n) / (b - a), 1) for n in sorted(set(names))}

        def loop_rate(a: float, b: float) -> float:
            inside = [s for t, s in stats if a <= t < b]
            if len(inside) < 2:
                return float("nan")
            return round((inside[-1]["frames_processed"] - inside[0]["frames_processed"])
                         / (inside[-1]["uptime_s"] - inside[0]["uptime_s"]), 1)

        last = stats[-1][1] if stats else {}
        gaps = [b[0] - a[0] for a, b in zip(stats, stats[1:]) if a[0] >= t1]
        report = {
            "config": args.config, "names": args.names, "unlimited": args.unlimited,
            "sent_s": round(t_sent - t1, 3),
            "jpegs_per_s_before": rate(t0, t1), "jpegs_per_s_after": rate(t_sent, t2),
            "frame_sets_per_s_before": loop_rate(t0, t1), "frame_sets_per_s_after": loop_rate(t_sent, t2),
            "longest_stats_gap_s_after": round(max(gaps), 2) if gaps else None,
            "rss_mb": [round(rss0, 1), round(rss1, 1)],
            "controls": last.get("controls"),
            "control_warnings": sum("control" in line and "WARNING" in line for line in stderr),
            "tracebacks": sum("Traceback" in line for line in stderr),
            "daemon_running": alive,
        }
        print(json.dumps(report, indent=2))
        session.close()
    finally:
        daemon.terminate()
        try:
            daemon.wait(20)
        except subprocess.TimeoutExpired:
            daemon.kill()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
