"""A chaos soak: `appliance run` as systemd runs it, with a fault every 10-20 s, and what it did
(`appliance bench chaos --minutes N`; bench/chaos_soak.py runs the same).

The daemon runs as its own process on the config's fake array (source.fake.stalled_file is
pointed at a file the soak writes), Zenoh on a free loopback port, a NOTIFY_SOCKET and
WATCHDOG_USEC=10 s (the unit's WatchdogSec), so every WATCHDOG=1 it sends is seen. One fault at a
time, dealt from a shuffled deck of the kinds (``faults``), so that each comes as often:

  view_gone     one camera delivers nothing for 2 s (stalled_file)
  array_gone    every camera delivers nothing for 3 s
  bad_control   garbage, NaN / 1e309 / eye == target, and 100 new viewpoint names on <p>/<box>/control
  stalled_sub   a second Zenoh session subscribes to <p>/<box>/** and blocks in its callback for 5 s
  sigstop       the daemon frozen (SIGSTOP) for 2 s, then SIGCONT

Reported: crashes (the daemon exiting), WARNING/ERROR lines and tracebacks on its stderr (the
most frequent), RSS over time (after a 30 s warm-up: first, last, min, max, drift), the rate of
frame sets processed (stats key) outside faults, per fault kind the time from the fault's end
to recovery (a live tool in a pose for camera faults and after SIGCONT, the rate back to 80 %
of its median otherwise), the share of poses with a live tool outside faults, and the
watchdog's gaps (the longest, how many exceed 10 s, the unit's WatchdogSec, and when the first
WATCHDOG=1 came after each SIGCONT). That last one is not a recovery: the daemon pings every
half WatchdogSec on its own clock, so after a 2 s stop the next ping is due anywhere in the
next 3 s (a ping due during the stop goes at once).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Sequence

import zenoh

from appliance.config import REPO
from appliance.errors import ApplianceError
from appliance.tomlfile import dumps_toml

DEFAULT_CONFIG = REPO / "config" / "box-5cam.toml"

FAULTS = ("view_gone", "array_gone", "bad_control", "stalled_sub", "sigstop")
WARMUP_S = 30.0
RSS_EVERY_S = 5.0          # the daemon's resident size is sampled this often
WATCHDOG_USEC = 10_000_000     # as the unit (WatchdogSec=10s): a ping every 5 s
UNIT_WATCHDOG_S = 10.0          # WatchdogSec in deploy/easyvis-appliance.service


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def soak_config(base: Path, stalled: Path, port: int, oracle: bool) -> dict:
    """The config at ``base`` with its paths made absolute, the stall file and a loopback port."""
    data = tomllib.loads(base.read_text())
    here = base.resolve().parent

    def absolute(table: dict, key: str) -> None:
        value = table.get(key)
        if value and not Path(value).is_absolute() and value != "sim":
            cand = here / value
            table[key] = str(cand if cand.exists() else REPO / value)

    det = data.setdefault("detector", {})
    for key in ("model", "head_model"):
        absolute(det, key)
    absolute(data.setdefault("calibration", {}), "file")
    absolute(data.setdefault("render", {}), "background")
    if oracle:
        det["type"] = "oracle"
    src = data.setdefault("source", {})
    src["type"] = "fake"
    src.setdefault("fake", {})["stalled_file"] = str(stalled)
    data["zenoh"] = {**data.get("zenoh", {}), "mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"],
                     "connect": []}
    return data


class Notify:
    """The NOTIFY_SOCKET: every datagram with its time."""

    def __init__(self, path: Path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.watchdog: list[float] = []
        self.status = ""
        self.ready = threading.Event()
        self.done = False
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while not self.done:
            try:
                msg = self.sock.recv(4096).decode()
            except socket.timeout:
                continue
            except OSError:
                return
            now = time.monotonic()
            for line in msg.split("\n"):
                if line == "WATCHDOG=1":
                    self.watchdog.append(now)
                elif line == "READY=1":
                    self.ready.set()
                elif line.startswith("STATUS="):
                    self.status = line[7:]


class Watcher:
    """A display's Zenoh session: stats (rate, processed) and poses (a live tool or not), timed."""

    def __init__(self, session: zenoh.Session, base: str):
        self.stats: list[tuple[float, dict]] = []
        self.poses: list[tuple[float, bool]] = []
        self.lock = threading.Lock()
        self.subs = [session.declare_subscriber(f"{base}/stats", self._on_stats),
                     session.declare_subscriber(f"{base}/pose", self._on_pose)]

    def _on_stats(self, sample: zenoh.Sample) -> None:
        try:
            data = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.stats.append((time.monotonic(), data))

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            data = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        live = any(not t.get("held") and (t.get("keypoints_mm") or [None] * 3)[2] is not None
                   for t in data.get("tools", []))
        with self.lock:
            self.poses.append((time.monotonic(), live))


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def write_stalled(path: Path, cameras: list[str]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(f"{c}\n" for c in cameras))
    os.replace(tmp, path)       # a new inode: the fake array sees the change at once


class Soak:
    """One soak: the daemon, its NOTIFY_SOCKET, a display's session, the faults; run() -> report."""

    def __init__(self, minutes: float, config: str | Path = DEFAULT_CONFIG, oracle: bool = False,
                 seed: int = 0, faults: Sequence[str] = FAULTS):
        unknown = [f for f in faults if f not in FAULTS]
        if unknown or not faults:
            raise ApplianceError(f"--faults {','.join(faults)}: the kinds are {', '.join(FAULTS)}")
        if minutes <= 0:
            raise ApplianceError(f"--minutes {minutes:g}: a soak runs for some time")
        self.args = argparse.Namespace(minutes=minutes, config=str(config), oracle=oracle, seed=seed,
                                       faults=list(faults))
        self.rng = random.Random(seed)
        base_cfg = Path(config)
        if not base_cfg.is_file():
            raise ApplianceError(f"--config {config}: no such file")
        self.tmp = Path(tempfile.mkdtemp(prefix="chaos-soak-"))
        self.stalled = self.tmp / "stalled"
        self.port = free_port()
        data = soak_config(base_cfg, self.stalled, self.port, oracle)
        self.box = data.get("box", "box0")
        self.base = f"{data['zenoh'].get('prefix', 'easyvis')}/{self.box}"
        self.cfg = self.tmp / "soak.toml"
        self.cfg.write_text(dumps_toml(data))
        self.faults: list[dict] = []
        self.rss: list[tuple[float, float]] = []

    def start(self) -> None:
        self.notify = Notify(self.tmp / "notify.sock")
        env = dict(os.environ, NOTIFY_SOCKET=str(self.tmp / "notify.sock"), WATCHDOG_USEC=str(WATCHDOG_USEC))
        env.pop("WATCHDOG_PID", None)
        self.stderr = open(self.tmp / "daemon.stderr", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "run", "--config", str(self.cfg),
                                      "--quiet"], cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=self.stderr)
        end = time.monotonic() + 300
        while not self.notify.ready.wait(0.5):
            if self.proc.poll() is not None or time.monotonic() > end:
                why = (f"exited {self.proc.returncode}" if self.proc.poll() is not None else
                       "did not get ready in 300 s")
                self.proc.kill()
                tail = (self.tmp / "daemon.stderr").read_text(errors="replace").strip().splitlines()[-1:]
                raise ApplianceError(f"the daemon {why}: {tail[0] if tail else ''} (see {self.tmp / 'daemon.stderr'})")
        conf = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{self.port}"]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        self.watcher = Watcher(self.session, self.base)
        self.control = self.session.declare_publisher(f"{self.base}/control")
        self.cameras = self._cameras()

    def _cameras(self) -> list[str]:
        end = time.monotonic() + 10
        while time.monotonic() < end:
            with self.watcher.lock:
                if self.watcher.stats:
                    return sorted(self.watcher.stats[-1][1].get("views_missing", {}))
            time.sleep(0.2)
        raise ApplianceError("no stats from the daemon in 10 s")

    # -- faults -------------------------------------------------------------------
    def fault(self, kind: str) -> dict:
        f = {"kind": kind, "start": time.monotonic()}
        if kind == "view_gone":
            cam = self.rng.choice(self.cameras)
            f["detail"] = cam
            write_stalled(self.stalled, [cam])
            time.sleep(2.0)
            write_stalled(self.stalled, [])
        elif kind == "array_gone":
            write_stalled(self.stalled, self.cameras)
            time.sleep(3.0)
            write_stalled(self.stalled, [])
        elif kind == "bad_control":
            bad = [b"\xff\xfe not json", b"{}", b'{"name": "side", "eye": [NaN, 0, 0]}',
                   b'{"name": "side", "eye": [1e309, 0, 0]}', b'{"name": "side", "eye": [0, 0, 0], "target": [0, 0, 0]}',
                   b'{"name": "side", "eye": "up"}', b"[" * 10000]
            for payload in bad:
                self.control.put(payload)
            names = [f"chaos{self.rng.randrange(10**6)}" for _ in range(100)]
            for name in names:
                eye = [self.rng.uniform(-200, 200), self.rng.uniform(-200, 200), self.rng.uniform(50, 250)]
                self.control.put(json.dumps({"name": name, "eye": eye, "target": [0, 0, 0]}).encode())
            f["detail"] = f"{len(bad)} malformed, {len(names)} new viewpoint names"
            time.sleep(1.0)
        elif kind == "stalled_sub":
            conf = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{self.port}"]},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
            other = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
            release = threading.Event()
            sub = other.declare_subscriber(f"{self.base}/**", lambda s: release.wait(10))
            time.sleep(5.0)
            release.set()
            sub.undeclare()
            other.close()
        elif kind == "sigstop":
            self.proc.send_signal(signal.SIGSTOP)
            time.sleep(2.0)
            self.proc.send_signal(signal.SIGCONT)
        f["end"] = time.monotonic()
        return f

    def recovered(self, f: dict, rate_ok: float) -> float | None:
        """Seconds from the fault's end to recovery (None: not seen)."""
        end = f["end"]
        if f["kind"] in ("view_gone", "array_gone", "sigstop"):
            with self.watcher.lock:
                live = [t for t, ok in self.watcher.poses if t > end and ok]
            return live[0] - end if live else None
        with self.watcher.lock:
            ok = [t for t, s in self.watcher.stats if t > end and s.get("fps", 0) >= rate_ok]
        return max(0.0, ok[0] - end - 1.0) if ok else None      # stats come once a second

    # -- the run ------------------------------------------------------------------
    def run(self) -> dict:
        t0 = time.monotonic()
        end = t0 + self.args.minutes * 60
        next_fault = t0 + WARMUP_S
        next_rss = t0
        crashed = None
        deck: list[str] = []
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                crashed = self.proc.returncode
                break
            now = time.monotonic()
            if now >= next_rss:
                r = rss_mb(self.proc.pid)
                if r is not None:
                    self.rss.append((now - t0, r))
                next_rss = now + RSS_EVERY_S
            if now >= next_fault:
                if not deck:
                    deck = list(self.args.faults)
                    self.rng.shuffle(deck)
                kind = deck.pop()
                self.faults.append(self.fault(kind))
                next_fault = time.monotonic() + self.rng.uniform(10, 20)
            time.sleep(0.1)
        time.sleep(3.0)     # the last fault's recovery
        if crashed is None:
            crashed = self.proc.poll()
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = "killed after 30 s"
        self.notify.done = True
        self.session.close()
        self.stderr.close()
        return self.report(t0, crashed, rc)

    def in_fault(self, t: float, pad_s: float = 1.0) -> bool:
        return any(f["start"] <= t <= f["end"] + pad_s for f in self.faults)

    def report(self, t0: float, crashed, rc) -> dict:
        lines = (self.tmp / "daemon.stderr").read_text(errors="replace").splitlines()
        problems = collections.Counter()
        for line in lines:
            for level in (" WARNING ", " ERROR ", " CRITICAL "):
                if level in line:
                    problems[line.split(level, 1)[1][:90]] += 1
        tracebacks = sum(line.startswith("Traceback") for line in lines)
        with self.watcher.lock:
            stats = list(self.watcher.stats)
            poses = list(self.watcher.poses)
        calm = [s["fps"] for t, s in stats if t > t0 + WARMUP_S and not self.in_fault(t, 2.0)]
        rate = statistics.median(calm) if calm else 0.0
        recovery = collections.defaultdict(list)
        for f in self.faults:
            recovery[f["kind"]].append(self.recovered(f, 0.8 * rate))
        calm_poses = [ok for t, ok in poses if t > t0 + WARMUP_S and not self.in_fault(t, 1.0)]
        wd = [t for t in self.notify.watchdog if t > t0]
        gaps = [b - a for a, b in zip(wd, wd[1:])]
        cont = [next((t - f["end"] for t in wd if t > f["end"]), None) for f in self.faults if f["kind"] == "sigstop"]
        cont = [x for x in cont if x is not None]
        rss = [r for t, r in self.rss if t >= WARMUP_S]
        return {
            "minutes": self.args.minutes, "config": str(self.args.config),
            "detector": "oracle" if self.args.oracle else "config's", "seed": self.args.seed,
            "crashed": crashed, "exit_code_on_sigterm": rc,
            "faults": collections.Counter(f["kind"] for f in self.faults),
            "recovery_s": {k: {"n": len(v), "seen": sum(x is not None for x in v),
                               "max": round(max((x for x in v if x is not None), default=float("nan")), 2),
                               "median": round(statistics.median([x for x in v if x is not None]), 2)
                               if any(x is not None for x in v) else None}
                           for k, v in recovery.items()},
            "rate_outside_faults": {"median": round(rate, 2), "min": round(min(calm), 2) if calm else None},
            "live_pose_share_outside_faults": round(sum(calm_poses) / len(calm_poses), 4) if calm_poses else None,
            "poses": len(poses),
            "watchdog": {"pings": len(wd), "max_gap_s": round(max(gaps), 2) if gaps else None,
                         "gaps_over_unit_watchdog": sum(g > UNIT_WATCHDOG_S for g in gaps),
                         "after_sigcont_s": {"median": round(statistics.median(cont), 2), "max": round(max(cont), 2)}
                         if cont else None},
            "rss_mb": {"first": round(rss[0], 1), "last": round(rss[-1], 1), "min": round(min(rss), 1),
                       "max": round(max(rss), 1), "drift": round(rss[-1] - rss[0], 1),
                       # the second half's growth and a sample a minute: a plateau reached late and
                       # a steady climb have the same two ends
                       "growth_second_half": round(rss[-1] - rss[len(rss) // 2], 1),
                       "every_minute": [round(r, 1) for r in rss[::round(60 / RSS_EVERY_S)]]} if rss else None,
            "stderr": {"lines": len(lines), "tracebacks": tracebacks,
                       "warnings_errors": sum(problems.values()),
                       "most_frequent": problems.most_common(6)},
            "daemon_log": str(self.tmp / "daemon.stderr"),
        }


def soak(minutes: float, config: str | Path = DEFAULT_CONFIG, oracle: bool = False, seed: int = 0,
         faults: Sequence[str] = FAULTS) -> dict:
    """Run one soak of ``minutes`` and return its report (see the module's docstring)."""
    s = Soak(minutes, config, oracle, seed, faults)
    s.start()
    return s.run()


GOALS = "issue 20: no crash, no restart, recovery <= 1 s, live poses >= 99 % outside faults, RSS drift <= 20 MB / 30 min"


def passed(report: dict) -> bool:
    """The daemon never exited and stopped cleanly on SIGTERM (the goals are in ``summary``)."""
    return report["crashed"] is None and report["exit_code_on_sigterm"] == 0


def summary(report: dict) -> str:
    """A few lines against the issue's goals."""
    rec = report["recovery_s"]
    worst = max((v["max"] for v in rec.values() if v["seen"]), default=float("nan"))
    unseen = sum(v["n"] - v["seen"] for v in rec.values())
    rss = report["rss_mb"] or {}
    share = report["live_pose_share_outside_faults"]
    return "\n".join([
        f"chaos soak, {report['minutes']:g} min, {sum(report['faults'].values())} faults "
        f"({', '.join(f'{k} {n}' for k, n in sorted(report['faults'].items()))}); {GOALS}",
        f"  crashed: {'no' if report['crashed'] is None else report['crashed']}, exit on SIGTERM: "
        f"{report['exit_code_on_sigterm']}, tracebacks: {report['stderr']['tracebacks']}",
        f"  recovery: worst {worst:.2f} s" + (f", {unseen} not seen" if unseen else ""),
        f"  rate outside faults: {report['rate_outside_faults']['median']} frame sets/s; live poses: "
        f"{share * 100:.1f} %" if share is not None else "  no poses outside faults",
        f"  RSS: {rss.get('first')} -> {rss.get('last')} MB (drift {rss.get('drift')} MB, max "
        f"{rss.get('max')}, second half +{rss.get('growth_second_half')}); watchdog: longest gap "
        f"{report['watchdog']['max_gap_s']} s" + (
            f", first ping after SIGCONT {wd['median']} s median, {wd['max']} s max (its period's phase)"
            if (wd := report['watchdog'].get('after_sigcont_s')) else ""),
    ])
