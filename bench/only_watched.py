"""What render.only_watched saves: the 5-view daemon loop (the config's model detector, Zenoh on
loopback) run twice in one process, once with a display subscribed to every view and once with
none, side by side: frame sets/s, CPU ms a frame set (process time, all threads), the render
stage's median and the views skipped.

    .venv/bin/python bench/only_watched.py --seconds 15
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from loopback import free_port  # noqa: E402

from appliance.config import load_config  # noqa: E402
from appliance.config.models import Zenoh  # noqa: E402
from appliance.lab.machine import machine  # noqa: E402
from appliance.pipeline.loop import Pipeline  # noqa: E402
from appliance.publish.publisher import Publisher, open_session  # noqa: E402
from appliance.sim.clip import render_clip  # noqa: E402


def run(cfg, clip, seconds: float, watched: bool) -> dict:
    p = Pipeline(cfg, clip=clip)
    with Publisher(cfg.zenoh, cfg.box, status=p.status, on_control=p.on_control) as pub:
        p.publisher = pub
        runner = threading.Thread(target=p.run, kwargs={"duration_s": seconds + 30})
        runner.start()
        display = open_session(Zenoh(mode="client", listen=[], connect=list(cfg.zenoh.listen), prefix=cfg.zenoh.prefix))
        sub = display.declare_subscriber(f"{cfg.zenoh.prefix}/{cfg.box}/view/**", lambda s: None) if watched else None
        try:
            p.first_done.wait(60)
            time.sleep(2.0)                                  # past the warm-up
            s0, c0, t0 = p.status(), time.process_time(), time.monotonic()
            time.sleep(seconds)
            s1, c1, t1 = p.status(), time.process_time(), time.monotonic()
        finally:
            if sub is not None:
                sub.undeclare()
            display.close()
            p.stop.set()
            runner.join()
    n = s1.frames_processed - s0.frames_processed
    return {"rate": n / (t1 - t0), "cpu_ms": (c1 - c0) * 1e3 / max(1, n),
            "render_ms": s1.stages["render"].median_ms if "render" in s1.stages else None,
            "unwatched": s1.views_unwatched - s0.views_unwatched, "published": pub.counts["views"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "config" / "box-5cam.toml"))
    ap.add_argument("--seconds", type=float, default=15.0)
    args = ap.parse_args()
    cfg = load_config(Path(args.config))
    cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={
        "listen": [f"tcp/127.0.0.1:{free_port()}"], "connect": []})})
    clip = render_clip(cfg)
    print(f"{machine()}; {args.config}, {args.seconds:.0f} s each")
    rows = [("watched", run(cfg, clip, args.seconds, True)), ("nobody watching", run(cfg, clip, args.seconds, False)),
            ("watched again", run(cfg, clip, args.seconds, True))]
    for name, r in rows:
        print(f"{name:<16} {r['rate']:5.1f} frame sets/s, CPU {r['cpu_ms']:5.1f} ms a frame set, "
              f"render median {r['render_ms']} ms, views skipped {r['unwatched']}")
    w = (rows[0][1]["cpu_ms"] + rows[2][1]["cpu_ms"]) / 2
    print(f"CPU a frame set, nobody watching / watched: {rows[1][1]['cpu_ms'] / w:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
