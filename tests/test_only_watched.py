"""render.only_watched: a viewpoint is rendered and published only while a display subscribes
to it (real Zenoh on loopback, a real EGL renderer)."""
from __future__ import annotations

import threading
import time

import pytest
import zenoh

from appliance.config import parse_config
from appliance.config.models import Zenoh
from appliance.pipeline.loop import Pipeline
from appliance.publish.publisher import Publisher, open_session
from appliance.sim.clip import render_clip
from loopback import free_port, wait_until


def _cfg(only_watched: bool):
    return parse_config({"detector": {"type": "oracle"},
                         "source": {"fake": {"clip_frames": 20, "fps": 20}},
                         "render": {"only_watched": only_watched, "viewpoints": [
                             {"name": "side", "eye": [150, -170, 110], "target": [0, 15, 5]},
                             {"name": "top", "eye": [0, 0, 300], "target": [0, 10, 0]}]},
                         "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"], "prefix": "easyvis-watch"},
                         "pipeline": {"warmup_frames": 2}})


def _run(cfg, seconds: float, subscribe_after: dict[float, str]):
    """Run the pipeline; subscribe a display to view/<name> at the given times (s after the
    first frame set); return the JPEGs seen per view with the time each arrived, and the status."""
    p = Pipeline(cfg, clip=render_clip(cfg))
    base = f"{cfg.zenoh.prefix}/{cfg.box}"
    seen: dict[str, list[float]] = {}
    lock = threading.Lock()

    def on_view(s: zenoh.Sample) -> None:
        with lock:
            seen.setdefault(str(s.key_expr).rsplit("/", 1)[1], []).append(time.monotonic())

    with Publisher(cfg.zenoh, cfg.box, status=p.status, on_control=p.on_control) as pub:
        p.publisher = pub
        runner = threading.Thread(target=p.run, kwargs={"duration_s": seconds + 6})
        runner.start()
        display = open_session(Zenoh(mode="client", listen=[], connect=list(cfg.zenoh.listen),
                                     prefix=cfg.zenoh.prefix))
        subs = []
        try:
            assert p.first_done.wait(20)
            t0 = time.monotonic()
            for at, name in sorted(subscribe_after.items()):
                time.sleep(max(0.0, t0 + at - time.monotonic()))
                subs.append((time.monotonic(), name, display.declare_subscriber(f"{base}/view/{name}", on_view)))
            time.sleep(max(0.0, t0 + seconds - time.monotonic()))
            status = p.status()
            since = {name: t for t, name, _ in subs}
            while subs:           # no more seen from here on, then count what was published
                subs.pop()[2].undeclare()
            time.sleep(0.1)       # the count comes just after each put returns
            published = pub.counts["views"]
        finally:
            for *_, s in subs:
                s.undeclare()
            display.close()
            p.stop.set()
            runner.join()
    return seen, since, status, published, p


@pytest.mark.slow
def test_only_the_watched_viewpoint_is_rendered():
    seen, since, status, published, p = _run(_cfg(True), 5.0, {1.0: "side", 3.0: "top"})
    assert p.errors == []
    side, top = seen.get("side", []), seen.get("top", [])
    assert len(side) >= 40, f"side: {len(side)} JPEGs in 4 s watched"
    # nothing was rendered for "top" before its display came; after it, within half a second
    assert top and min(top) - since["top"] < 0.5
    assert len(top) >= 20
    # before any display, and "top" for its first 3 s: views skipped, counted in the status
    assert status.views_unwatched >= 2 * 20 + 2 * 20 - 10
    assert published >= len(side) + len(top)


@pytest.mark.slow
def test_off_renders_every_viewpoint_for_nobody():
    seen, _, status, published, _ = _run(_cfg(False), 2.0, {})
    assert seen == {} and status.views_unwatched == 0
    assert published >= 2 * 2 * 15          # both views, about 20 frame sets/s, nobody listening
