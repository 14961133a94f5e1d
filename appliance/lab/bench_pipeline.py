"""`appliance bench pipeline`: stage timings of the whole loop, shaped like the paper's
timing figure, for 5 and 10 views with one 640x480 novel view rendered and
published to a real Zenoh subscriber on loopback (a display in its own process, so
the resident size measured is the daemon's alone). The fake arrays replay
pre-rendered clips, so the simulator is not counted. Also the daemon's resident
memory, sampled once a second (``--duration 600`` for the 10-minute soak).
"""
from __future__ import annotations

import json
import os
import socket
import threading
import time
import subprocess
import sys
from pathlib import Path

import numpy as np

from appliance.config import load_config
from appliance.lab.machine import machine


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def thread_cpu_s() -> dict[int, float]:
    """CPU seconds (user + system) of each of this process's threads, by native thread id."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:           # the thread ended meanwhile
            continue
        out[int(task.name)] = (int(fields[11]) + int(fields[12])) / tick
    return out


def cpu_share(before: dict[int, float], after: dict[int, float], names: dict[int, str],
              frames: int) -> dict:
    """Core-ms per processed frame set, split into the pipeline's named threads and the rest
    (ONNX Runtime's pool, Zenoh, EGL), and the whole process's share of the machine's cores."""
    by = {}
    for tid, s in after.items():
        name = names.get(tid, "other")
        by[name] = by.get(name, 0.0) + s - before.get(tid, 0.0)
    per = {k: round(1e3 * v / max(frames, 1), 1) for k, v in sorted(by.items()) if v * 1e3 >= 0.05 * max(frames, 1)}
    return {"core_ms_per_frame_set": round(sum(by.values()) * 1e3 / max(frames, 1), 1), "by_thread": per}


class _Column:
    """A float column of fixed capacity, filled by ``append`` (later values past it are dropped)."""

    def __init__(self, cap: int):
        self._a = np.full(cap, np.nan)
        self._n = 0

    def append(self, x: float) -> None:
        if self._n < len(self._a):
            self._a[self._n] = x
            self._n += 1

    def __len__(self) -> int:
        return self._n

    def __array__(self, dtype=None, copy=None):
        return self._a[:self._n] if dtype is None else self._a[:self._n].astype(dtype)


def _cpu(cpu0: dict[int, float], wall0: float, last: dict, names: dict[int, str]) -> dict:
    if not last:
        return {"core_ms_per_frame_set": None, "by_thread": {}, "cores_busy": None, "cores": os.cpu_count()}
    cpu1 = last["cpu"]
    busy = sum(s - cpu0.get(t, 0.0) for t, s in cpu1.items()) / max(last["at"] - wall0, 1e-9)
    return {**cpu_share(cpu0, cpu1, names, last["frames"]), "cores_busy": round(busy, 2),
            "cores": os.cpu_count()}


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


# The display process: subscribe, count views and poses until stdin says stop, print the counts.
DISPLAY = """
import json, sys, threading, zenoh
zc = zenoh.Config()
zc.insert_json5("mode", '"client"')
zc.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
zc.insert_json5("scouting/multicast/enabled", "false")
zc.insert_json5("scouting/gossip/enabled", "false")
s = zenoh.open(zc)
got, lock = {"views": 0, "poses": 0}, threading.Lock()
def on(sample):
    with lock:
        got["views" if "/view/" in str(sample.key_expr) else "poses"] += 1
sub = s.declare_subscriber(sys.argv[2], on)
sys.stdin.readline()
sub.undeclare()
s.close()
print(json.dumps(got), flush=True)
"""


def _bench_config(config: Path, detector: str, fps: float | None, more=lambda cfg: {}):
    """``config`` as a bench runs it: the oracle for ``detector = "oracle"``, the fake array at
    ``fps`` if given, and the sections ``more(cfg)`` returns."""
    cfg = load_config(config)
    upd = more(cfg)
    if detector == "oracle":
        upd["detector"] = cfg.detector.model_copy(update={"type": "oracle"})
    if fps:
        upd["source"] = cfg.source.model_copy(update={"fake": cfg.source.fake.model_copy(update={"fps": fps})})
    return cfg.model_copy(update=upd)


def bench_one(config: Path, duration_s: float, detector: str, fps: float | None) -> dict:
    from appliance.memory import limit_malloc_arenas
    from appliance.pipeline.loop import Pipeline
    from appliance.publish.publisher import Publisher
    from appliance.sim.clip import render_clip

    limit_malloc_arenas()      # as `appliance run` does
    port = _free_port()
    cfg = _bench_config(config, detector, fps, lambda c: {
        "zenoh": c.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{port}"], "connect": []}),
        "render": c.render.model_copy(update={"viewpoints": c.render.viewpoints[:1]})})
    clip = render_clip(cfg)
    pipe = Pipeline(cfg, clip=clip)
    pub = Publisher(cfg.zenoh, cfg.box, status=pipe.status, on_control=pipe.on_control)
    pipe.publisher = pub
    # a display on the other end of loopback, as an operating-room monitor would be: its own
    # process, so that the resident size measured here is the daemon's alone
    display = subprocess.Popen([sys.executable, "-c", DISPLAY, f"tcp/127.0.0.1:{port}",
                                f"{cfg.zenoh.prefix}/{cfg.box}/**"],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    rss, names, last = [], {}, {}
    # the published poses against the clip's truth, at the rate the loop really runs (it skips
    # the frame sets it cannot take): what a display sees
    from drivers.fake import clip_frame

    from appliance.lab.eval_reconstruction import pose_errors, pose_medians, score_poses

    # preallocated and touched now: growing lists (12 500 poses, four floats each, in a 5-view
    # soak) read as 3 MB of the daemon's own growth
    cap = int(duration_s * cfg.source.fake.fps * (cfg.sim.graspers + 1)) + 64
    err = {k: _Column(cap) for k in pose_errors()}
    bounce = cfg.source.fake.replay == "bounce"
    pipe.on_processed = lambda p: score_poses(
        p.rec, clip.truths[clip_frame(p.fs.sequence, len(clip.truths), bounce)], err)

    def on_second(_stats):
        rss.append(rss_mb())
        names.update({t.native_id: t.name for t in threading.enumerate() if t.native_id})
        # the threads' CPU while they all still run (pipe.run ends them); the frame sets so far
        last.update(cpu=thread_cpu_s(), at=time.monotonic(), frames=pipe.stats.processed)

    try:
        cpu0, wall0 = thread_cpu_s(), time.monotonic()
        pipe.run(duration_s, on_second=on_second)
        snap = pipe.status().model_dump()
    finally:
        try:
            out, _ = display.communicate("stop\n", timeout=10)
            got = json.loads(out.strip().splitlines()[-1])
        except (subprocess.TimeoutExpired, ValueError, IndexError):
            display.kill()
            got = {"views": 0, "poses": 0}
        pub.close()
    half = len(rss) // 2
    return {"config": str(config), "machine": machine(), "views": len(pipe.rig),
            "detector": pipe.detector.provider or detector,
            "source_fps": cfg.source.fake.fps, "duration_s": duration_s, "fps": snap["frames_processed"] / duration_s,
            "frames_in": snap["frames_in"], "frames_processed": snap["frames_processed"],
            "frames_dropped": snap["frames_dropped"], "deadline_misses": snap["deadline_misses"],
            "degrade_level_end": snap["degrade_level"], "latency_ms": snap["latency"], "stages_ms": snap["stages"],
            "detector_passes": snap.get("detector_passes", {}), "caught_next": pipe.caught_next,
            "received": got, "rss_mb": {"first": rss[0] if rss else None, "max": max(rss) if rss else None,
                                        "last": rss[-1] if rss else None,
                                        "growth_second_half": (rss[-1] - rss[half]) if len(rss) > 2 else None,
                                        # one sample every 30 s: a slow climb and a plateau look alike in the ends
                                        "every_30s": [round(x, 1) for x in rss[::30]]},
            "cpu": _cpu(cpu0, wall0, last, names),
            "accuracy": pose_medians(err),
            "errors": pipe.errors[:5]}


def bench_naive_one(config: Path, duration_s: float, detector: str, fps: float | None) -> dict:
    """The straightforward pipeline (lab/naive.py) on ``config``, scored as bench_one scores the
    product, for the ratio ``bench pipeline --naive`` prints."""
    from drivers.fake import clip_frame

    from appliance.lab.eval_reconstruction import pose_errors, pose_medians, score_poses
    from appliance.lab.naive import run_naive
    from appliance.memory import limit_malloc_arenas
    from appliance.sim.clip import render_clip

    limit_malloc_arenas()
    cfg = _bench_config(config, detector, fps)     # every viewpoint: the naive loop renders them all
    clip = render_clip(cfg)
    err = pose_errors()
    bounce = cfg.source.fake.replay == "bounce"
    r = run_naive(cfg, duration_s, clip, on_processed=lambda fs, rec: score_poses(
        rec, clip.truths[clip_frame(fs.sequence, len(clip.truths), bounce)], err))
    return {**r, "config": str(config), "machine": machine(), "source_fps": cfg.source.fake.fps,
            "viewpoints": len(cfg.render.viewpoints), "accuracy": pose_medians(err)}


def format_naive(naive: dict, product: dict) -> str:
    """The baseline's line and the product's ratio to it, same config, same run."""
    a = naive.get("accuracy") or {}
    return (f"    naive baseline (one thread, every view's whole frame each frame set, full decode, "
            f"{naive['viewpoints']} viewpoint(s)): {naive['fps']:.1f} frame sets/s, latency median "
            f"{naive['latency_ms']['median_ms']:.1f} ms p99 {naive['latency_ms']['p99_ms']:.1f} ms"
            + (f", wrist {a['wrist_median']:.2f} mm, jaws {a['jaw_median'] or float('nan'):.2f} mm"
               if a.get("tool_poses") else "")
            + f"\n    product / naive: rate {product['fps'] / max(naive['fps'], 1e-9):.2f}x, latency median "
            f"{naive['latency_ms']['median_ms'] / max(product['latency_ms']['median_ms'], 1e-9):.2f}x lower")


def _accuracy_line(a: dict | None) -> str:
    if not a or not a.get("tool_poses"):
        return ""
    return (f"    published poses against the truth ({a['tool_poses']}), median: wrist {a['wrist_median']:.2f} mm, "
            f"jaws {a['jaw_median'] or float('nan'):.2f} mm, shaft {a['shaft_deg_median'] or float('nan'):.2f} deg"
            + (f"; {a['jaws_unknown']} with their jaws unknown" if a.get("jaws_unknown") else "") + "\n")


def format_result(r: dict) -> str:
    st = "  ".join(f"{k} {v['median_ms']:.1f}/{v['p99_ms']:.1f}" for k, v in r["stages_ms"].items())
    return (f"{r['views']:>2} views ({r['detector']}, {r['machine']}): {r['fps']:.1f} frame sets/s of {r['source_fps']:.0f} offered, "
            f"latency capture->publish median {r['latency_ms']['median_ms']:.1f} ms p99 {r['latency_ms']['p99_ms']:.1f} ms, "
            f"dropped {r['frames_dropped']} (waited for the next {r.get('caught_next', 0)}), over budget "
            f"{r['deadline_misses']}, degrade level {r['degrade_level_end']}\n"
            f"    stage ms median/p99: {st}"
            + (f" (detect passes: full {r['detector_passes'].get('full', 0)}, windows "
               f"{r['detector_passes']['windows']}; views read per frame set "
               f"{r['views'] - r['detector_passes'].get('views_skipped', 0) / max(r['frames_processed'], 1):.1f}"
               f" of {r['views']})" if r.get("detector_passes", {}).get("windows") else "")
            + "\n"
            f"    display received {r['received']['views']} views, {r['received']['poses']} poses; "
            f"RSS {r['rss_mb']['first']:.0f} -> {r['rss_mb']['last']:.0f} MB (max {r['rss_mb']['max']:.0f})\n"
            + _accuracy_line(r.get("accuracy")) +
            f"    CPU {r['cpu']['core_ms_per_frame_set']:.1f} core-ms a frame set, {r['cpu']['cores_busy']:.2f} of "
            f"{r['cpu']['cores']} cores busy; by thread: "
            + ", ".join(f"{k} {v:.1f}" for k, v in r["cpu"]["by_thread"].items()))
