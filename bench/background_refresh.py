"""The loop's rate with a background capture running beside it (`appliance background refresh`):
frame sets a second for --seconds without one, then while one runs, side by side, and the ratio
(the goal: a drop of at most 20 %).

    .venv/bin/python bench/background_refresh.py [-c config/box-5cam.toml] [--seconds 20]
                                                 [--detector model|oracle] [--frames 5]

The daemon's pipeline and its Zenoh session on a free loopback port, in this process, as
`appliance bench pipeline` runs it (no display subscribes: the views are rendered and encoded,
their puts go nowhere). render.background is pointed at a file in a temporary folder, a plain
square to begin with; the capture is asked as the background/capture queryable would ask it
(Pipeline.on_background) and runs as in the daemon: frame sets from the loop, the stereo in a
process at background.refresh_nice. The window "with" is from the request until the render
thread has drawn the new mesh. Prints the machine (appliance/lab/machine.py) and, with --out,
writes the numbers as JSON.
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.config import load_config  # noqa: E402
from appliance.lab.machine import machine  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def square(path: Path) -> None:
    """A grey 2 m square under the box: the background before the first capture."""
    v = np.array([(-1000, -1000, -1), (1000, -1000, -1), (1000, 1000, -1), (-1000, 1000, -1)], float)
    path.write_bytes(trimesh.Trimesh(v, np.array([(0, 1, 2), (0, 2, 3)]), process=False).export(file_type="glb"))


def rate(times: list[float], t0: float, t1: float) -> float:
    """Frame sets a second processed in [t0, t1)."""
    return sum(t0 <= t < t1 for t in times) / max(t1 - t0, 1e-9)


def bench(config: Path, seconds: float, detector: str, frames: int, timeout_s: float) -> dict:
    from appliance.pipeline.loop import Pipeline
    from appliance.publish.publisher import Publisher
    from appliance.publish.schema import BackgroundRequest
    from appliance.memory import limit_malloc_arenas
    from appliance.sim.clip import render_clip

    limit_malloc_arenas()          # as `appliance run` does
    tmp = Path(tempfile.mkdtemp(prefix="bench-bg-"))
    square(tmp / "background.glb")
    cfg = load_config(config)
    upd = {"zenoh": cfg.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{free_port()}"], "connect": []}),
           "render": cfg.render.model_copy(update={"background": str(tmp / "background.glb"),
                                                   "viewpoints": cfg.render.viewpoints[:1]})}
    if detector == "oracle":
        upd["detector"] = cfg.detector.model_copy(update={"type": "oracle"})
    cfg = cfg.model_copy(update=upd)
    clip = render_clip(cfg)
    pipe = Pipeline(cfg, clip=clip)
    pub = Publisher(cfg.zenoh, cfg.box, status=pipe.status, on_control=pipe.on_control)
    pipe.publisher = pub
    times: list[float] = []
    pipe.on_processed = lambda _done: times.append(time.monotonic())
    runner = threading.Thread(target=pipe.run, name="loop")
    runner.start()
    try:
        if not pipe.first_done.wait(120):
            raise SystemExit(f"the loop did not start: {pipe.errors[:3]}")
        time.sleep(2.0)                                    # warm-up: caches, the degrade level settles
        a0 = time.monotonic()
        time.sleep(seconds)
        a1 = b0 = time.monotonic()
        first = pipe.on_background(BackgroundRequest(frames=frames))
        while (s := pipe.refresh.status()).state not in ("done", "failed"):
            if time.monotonic() - b0 > timeout_s:
                raise SystemExit(f"the capture was not done in {timeout_s:g} s: {s.state}, {s.text}")
            time.sleep(0.1)
        b1 = time.monotonic()
        time.sleep(min(seconds, 5.0))                      # after: the rate comes back
        c1 = time.monotonic()
    finally:
        pipe.stop.set()
        runner.join(timeout=30)
        pub.close()
    without, during, after = rate(times, a0, a1), rate(times, b0, b1), rate(times, b1, c1)
    return {"config": str(config), "machine": machine(), "views": len(pipe.rig), "detector": pipe.detector.provider
            or detector, "source_fps": cfg.source.fake.fps, "frames_wanted": first.frames_wanted,
            "without": {"seconds": round(a1 - a0, 1), "fps": round(without, 2)},
            "with_refresh": {"seconds": round(b1 - b0, 1), "fps": round(during, 2)},
            "after": {"seconds": round(c1 - b1, 1), "fps": round(after, 2)},
            "ratio": round(during / without, 3) if without else None,
            "refresh": s.model_dump(), "errors": pipe.errors[:5]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-c", "--config", type=Path, default=REPO / "config" / "box-5cam.toml")
    ap.add_argument("--seconds", type=float, default=20.0, help="the window without a capture")
    ap.add_argument("--detector", choices=["model", "oracle"], default="model")
    ap.add_argument("--frames", type=int, default=5, help="frame sets the capture takes")
    ap.add_argument("--timeout", type=float, default=600.0, help="give the capture up after this, s")
    ap.add_argument("--out", type=Path, help="also write the numbers as JSON")
    args = ap.parse_args()
    r = bench(args.config, args.seconds, args.detector, args.frames, args.timeout)
    print(f"{r['machine']}; {r['config']}: {r['views']} views at {r['source_fps']:g} fps offered, "
          f"detector {r['detector']}")
    print(f"{'':24}{'frame sets/s':>14}{'seconds':>10}")
    for name, key in (("without a capture", "without"), ("a capture running", "with_refresh"),
                      ("after it", "after")):
        print(f"{name:24}{r[key]['fps']:>14.2f}{r[key]['seconds']:>10.1f}")
    ref = r["refresh"]
    met = r["ratio"] is not None and r["ratio"] >= 0.8
    print(f"ratio {r['ratio'] or 0:.3f} (goal >= 0.80): {'met' if met else 'NOT met'}; "
          f"the capture: {ref['state']}, {ref['text']}, {ref['seconds']}")
    if args.out:
        args.out.write_text(json.dumps(r, indent=1) + "\n")
    return 0 if ref["state"] == "done" else 1


if __name__ == "__main__":          # the capture's process is spawned: it imports this file again
    sys.exit(main())
