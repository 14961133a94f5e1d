"""`appliance run`: the pipeline as a long-running service.

systemd protocol: STATUS= while starting, READY=1 once the first frame set has
gone all the way through, WATCHDOG=1 only while frame sets keep flowing (a
stalled pipeline stops the pings and systemd restarts the service), STATUS=
with the live rate once a second, STOPPING=1 on SIGTERM/SIGINT, then a clean exit.
"""
from __future__ import annotations

import ctypes
import logging
import signal
import sys
import time

from appliance.config import ApplianceConfig
from appliance.logs import setup_logging
from appliance.service.notify import Notifier, Watchdog

log = logging.getLogger("appliance.service.daemon")


def limit_malloc_arenas(n: int = 2) -> None:
    """At most ``n`` glibc malloc arenas, set before the pipeline's threads start. By default
    each thread that allocates gets its own arena, and frames decoded in the decode pool are
    freed by the detect thread: the 10-view soak's resident size kept creeping (+2.0 MB over
    its second 5 minutes; with 2 arenas +0.34 MB, at the same rate). Not glibc: nothing."""
    try:
        ctypes.CDLL("libc.so.6").mallopt(-8, int(n))   # M_ARENA_MAX
    except (OSError, AttributeError):
        pass


def run(cfg: ApplianceConfig, duration_s: float | None = None, quiet: bool = False,
        publish: bool = True) -> int:
    limit_malloc_arenas()
    setup_logging()
    notifier = Notifier()
    watchdog = Watchdog(notifier)
    notifier.status("starting: building the camera source and the model")
    from appliance.pipeline.loop import Pipeline
    from appliance.sim.clip import render_clip

    clip = None
    if cfg.source.type == "fake":
        notifier.status("starting: rendering the simulated box (cached after the first start)")
        clip = render_clip(cfg, progress=lambda m: notifier.status(f"starting: {m}"))
    pipeline = Pipeline(cfg, clip=clip)
    publisher = None
    if publish:
        from appliance.publish.publisher import Publisher

        publisher = Publisher(cfg.zenoh, cfg.box, status=pipeline.status, on_control=pipeline.on_control)
        pipeline.publisher = publisher

    def _stop(signum, _frame):
        notifier.stopping(f"stopping on {signal.Signals(signum).name}")
        pipeline.stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    state = {"ready": False, "processed": 0}

    def on_second(stats):
        snap = stats.model_dump()
        if publisher is not None:
            publisher.publish_stats(stats)
        if pipeline.first_done.is_set() and not state["ready"]:
            notifier.ready(f"running: {snap['fps']:.1f} frame sets/s")
            state["ready"] = True
        if snap["frames_processed"] > state["processed"]:  # frames flow: keep the watchdog fed
            watchdog.maybe_ping()
        state["processed"] = snap["frames_processed"]
        notifier.status(f"{snap['fps']:.1f} frame sets/s, latency {snap['latency']['median_ms']:.0f} ms, "
                        f"L{snap['degrade_level']}, dropped {snap['frames_dropped']}")
        if not quiet:
            print(pipeline.stats.line(snap), flush=True)

    log.info("running box %s: %d views, detector %s, zenoh %s %s", cfg.box, len(pipeline.rig),
             pipeline.detector.provider, cfg.zenoh.mode, cfg.zenoh.listen or cfg.zenoh.connect)
    t0 = time.monotonic()
    try:
        pipeline.run(duration_s, on_second=on_second)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if publisher is not None:
            publisher.close()
        notifier.close()
    snap = pipeline.status().model_dump()
    if not quiet:
        print(f"ran {time.monotonic() - t0:.1f} s: {snap['frames_processed']} frame sets processed, "
              f"{snap['frames_dropped']} dropped, {snap['deadline_misses']} over budget", file=sys.stderr)
    if pipeline.errors and not snap["frames_processed"]:
        log.error("no frame set was processed: %s", pipeline.errors[0])
        return 1
    return 0
