"""`appliance run`: the pipeline as a long-running service.

systemd protocol: STATUS= while starting, READY=1 once the first frame set has
gone all the way through, WATCHDOG=1 only while frame sets keep flowing (a
stalled pipeline stops the pings and systemd restarts the service), STATUS=
with the live rate once a second, STOPPING=1 on SIGTERM/SIGINT, then a clean exit.

Cameras that are missing (at start or later) are not a reason to stop: the loop runs on
the views there are, STATUS= and the stats name the missing ones, the V4L2 source keeps
looking for them. With no view at all nothing is processed; the watchdog is still fed
while the acquire thread keeps coming back from the source (the daemon is alive and
waiting; a restart would not bring a camera back), and READY=1 comes after
READY_WITHOUT_VIEWS_S so that systemd does not time the start out. A config or
calibration that cannot work exits 78 (EX_CONFIG), which the unit does not restart on.
"""
from __future__ import annotations

import logging
import signal
import sys
import time

from appliance.config import ApplianceConfig
from appliance.logs import setup_logging
from appliance.memory import limit_malloc_arenas
from appliance.service.notify import Notifier, Watchdog

log = logging.getLogger("appliance.service.daemon")

READY_WITHOUT_VIEWS_S = 3.0     # the loop has run this long with no view: ready, and says so
ACQUIRE_ALIVE_S = 2.0           # the acquire thread came back from the source within this: alive


def status_line(snap: dict, n_views: int) -> str:
    """STATUS= text: the rate, the views there and missing, latency, level, drops."""
    if snap.get("no_views_s") is not None:
        return (f"NO VIEWS for {snap['no_views_s']:.0f} s: cameras {', '.join(snap['missing_now'])} "
                f"missing; waiting for them (journal: why)")
    views = ""
    if snap.get("missing_now"):
        views = f", {snap['views_now']}/{n_views} views ({', '.join(snap['missing_now'])} missing)"
    warns = (snap.get("sync") or {}).get("warnings") or []
    sync = ""
    if warns:
        sync = f"; SYNC: {warns[0]['text']}" + (f" (+{len(warns) - 1} more)" if len(warns) > 1 else "")
    bg = snap.get("background") or {}
    background = ""
    if bg.get("state") in ("collecting", "reconstructing", "swapping"):
        background = f"; BACKGROUND {bg['state']} ({bg['elapsed_s']:.0f} s)"
    return (f"{snap['fps']:.1f} frame sets/s{views}, latency {snap['latency']['median_ms']:.0f} ms, "
            f"L{snap['degrade_level']}, dropped {snap['frames_dropped']}{sync}{background}")


class SyncLog:
    """Journal lines for the sync figures' warnings (a camera's skew or drift over the tolerance,
    frames out of it, trigger slips): one when a warning starts, again every ``repeat_s`` while it
    lasts, one when it clears. Keyed by camera and kind, so a figure that moves each second is
    not a new line each second."""

    def __init__(self, repeat_s: float = 60.0, clock=time.monotonic):
        self.repeat_s, self.clock = repeat_s, clock
        self.active: dict[tuple[str, str], float] = {}     # (camera, kind) -> last logged

    def update(self, sync: dict | None) -> None:
        now = self.clock()
        warns = {(w["camera"], w["kind"]): w["text"] for w in (sync or {}).get("warnings") or []}
        for key, text in warns.items():
            last = self.active.get(key)
            if last is None or now - last >= self.repeat_s:
                log.warning("sync: %s", text, extra={"CAMERA": key[0]})
                self.active[key] = now
        for key in sorted(set(self.active) - set(warns)):
            del self.active[key]
            log.info("sync: camera %s back within the tolerance (%s)", key[0], key[1].replace("_", " "),
                     extra={"CAMERA": key[0]})


class ViewLog:
    """Journal lines when cameras go missing from the frame sets and come back: a camera is
    reported gone after two stats ticks in a row without it (a single dropped frame is not news)."""

    def __init__(self):
        self.seen_missing: set[str] = set()
        self.reported: set[str] = set()

    def update(self, missing_now) -> None:
        now = set(missing_now)
        for cam in sorted((now & self.seen_missing) - self.reported):
            log.warning("camera %s missing from the frame sets", cam, extra={"CAMERA": cam})
            self.reported.add(cam)
        for cam in sorted(self.reported - now):
            log.info("camera %s back in the frame sets", cam, extra={"CAMERA": cam})
            self.reported.discard(cam)
        self.seen_missing = now


def refuse_open_network(cfg: ApplianceConfig) -> None:
    """StartError when the session would listen or connect beyond loopback without TLS and
    ``zenoh.insecure`` does not say it is meant: anyone on that network could then move the
    views and publish poses the displays would show, and a warning in the journal is read
    after the fact, if at all."""
    from appliance.errors import StartError
    from appliance.publish.security import exposure

    text = exposure(cfg.zenoh)
    if text and not cfg.zenoh.insecure:
        raise StartError(f"refusing to start: {text.removeprefix('zenoh: ')}")


def run(cfg: ApplianceConfig, duration_s: float | None = None, quiet: bool = False,
        publish: bool = True) -> int:
    limit_malloc_arenas()
    setup_logging()
    if publish:
        refuse_open_network(cfg)        # before the minutes of rendering the simulated box
    notifier = Notifier()
    watchdog = Watchdog(notifier)
    notifier.status("starting: building the camera source and the model")
    from appliance.pipeline.loop import Pipeline
    from appliance.sim.clip import render_clip

    clip = None
    if cfg.source.type == "fake":
        notifier.status("starting: rendering the simulated box (cached after the first start)")
        clip = render_clip(cfg, progress=lambda m: notifier.status(f"starting: {m}"))
    from drivers.source import SourceError

    from appliance.errors import CalibrationError, ConfigError, StartError

    try:
        pipeline = Pipeline(cfg, clip=clip)
    except (ConfigError, CalibrationError, SourceError) as exc:
        notifier.status(f"not started: {str(exc).splitlines()[0][:200]}")
        raise StartError(str(exc)) from None
    publisher = queries = None
    if publish:
        from appliance.publish.publisher import Publisher

        publisher = Publisher(cfg.zenoh, cfg.box, status=pipeline.status, on_control=pipeline.on_control,
                              resolve=cfg.resolve)
        pipeline.publisher = publisher
        publisher.serve_sessions(pipeline.on_session_control)     # training sessions (score/)
        from appliance.publish.background import BackgroundQueries

        # held until run() returns: a queryable dropped is a queryable undeclared
        queries = BackgroundQueries(
            publisher.session, publisher.base, pipeline.on_background, cfg.zenoh.control_rate_hz,
            cfg.zenoh.control_burst)

    def _stop(signum, _frame):
        notifier.stopping(f"stopping on {signal.Signals(signum).name}")
        pipeline.stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    state = {"ready": False, "processed": 0}
    views = ViewLog()
    sync_log = SyncLog()

    def on_second(stats):
        snap = stats.model_dump()
        if publisher is not None:
            publisher.publish_stats(stats)
        gone_s = snap.get("no_views_s")
        if pipeline.first_done.is_set() and not state["ready"]:
            notifier.ready(f"running: {snap['fps']:.1f} frame sets/s")
            state["ready"] = True
        elif not state["ready"] and gone_s is not None and gone_s >= READY_WITHOUT_VIEWS_S:
            notifier.ready(status_line(snap, len(pipeline.rig)))
            state["ready"] = True
        flowing = snap["frames_processed"] > state["processed"]
        waiting = gone_s is not None and time.monotonic() - pipeline.acquire_alive < ACQUIRE_ALIVE_S
        if flowing or waiting:      # frames flow, or the source answers without any: keep the watchdog fed
            watchdog.maybe_ping()
        state["processed"] = snap["frames_processed"]
        views.update(snap.get("missing_now") or ())
        sync_log.update(snap.get("sync"))
        notifier.status(status_line(snap, len(pipeline.rig)))
        if not quiet:
            print(pipeline.stats.line(snap), flush=True)

    from appliance.publish.security import describe

    log.info("running box %s: %d views, detector %s, zenoh %s %s (%s)", cfg.box, len(pipeline.rig),
             pipeline.detector.provider, cfg.zenoh.mode, cfg.zenoh.listen or cfg.zenoh.connect,
             describe(cfg.zenoh))
    t0 = time.monotonic()
    try:
        pipeline.run(duration_s, on_second=on_second)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if publisher is not None:
            log.info("background capture requests: %s", queries.counts())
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
