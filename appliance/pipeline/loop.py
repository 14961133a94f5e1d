"""The EasyVis2 pipeline (paper Fig. 1-2): acquire -> detect -> reconstruct -> render -> publish.

Three threads, each handing the newest item to the next through a one-slot
mailbox, so acquisition never waits on rendering and a slow stage drops stale
frame sets (counted) instead of falling behind:

    acquire thread:  source.read()                         -> frames mailbox
    main thread:     decode -> detect -> reconstruct -> track -> publish pose -> scene mailbox
                     -> plan the next frame set's detection (detector.observe)
                     (a frame set that waited nearly a frame interval gives way to the next:
                     pipeline.catch_next_ms)
    render thread:   render viewpoints (degrading when late) -> JPEG -> publish views
"""
from __future__ import annotations

import collections
import logging
import sys
import threading
import time
from dataclasses import dataclass

import cv2

from appliance.config import ApplianceConfig
from appliance.errors import ControlRefused
from appliance.logs import Throttled
from appliance.publish.messages import pose_message
from appliance.publish.publisher import Publisher
from appliance.reconstruct.reconstructor import Reconstruction, Reconstructor
from appliance.render.novel import NovelViews, load_background
from appliance.render.background_file import BackgroundFile
from appliance.pipeline.background_refresh import BackgroundRefresh
from appliance.pipeline.build import (build_detector, build_rig, build_source, check_rig, sync_tolerance_ns,
                                      viewpoint_bounds)
from appliance.publish.schema import BackgroundRequest, BackgroundStatus, FrameMeta, StatsMessage
from appliance.pipeline.stats import Degrader, LoopStats
from appliance.reconstruct.track import Tracker
from appliance.score.session import SessionScorer

log = logging.getLogger("appliance.pipeline.loop")

# catch_next_ms is tuned at 30 fps (20 of 33 ms); at a higher rate it would exceed the frame period
# and make every frame set wait for the next, halving the rate (5 views at 60 fps offered: 29.8/s)
CATCH_NEXT_MAX_PERIOD = 0.6


class Mailbox:
    """One slot; put() replaces an unread item (returns True if it did)."""

    def __init__(self):
        self._item = None
        self._cv = threading.Condition()

    def put(self, item) -> bool:
        with self._cv:
            replaced = self._item is not None
            self._item = item
            self._cv.notify()
            return replaced

    @property
    def pending(self) -> bool:
        return self._item is not None

    def get(self, timeout: float):
        with self._cv:
            if self._item is None:
                self._cv.wait(timeout)
            item, self._item = self._item, None
            return item


@dataclass
class Processed:
    fs: object            # drivers.source.FrameSet
    rec: Reconstruction
    started_ns: int       # when the main thread took the frame set
    dets: list | None = None    # V lists of Detection, as detect_frameset gave them


class Pipeline:
    def __init__(self, cfg: ApplianceConfig, publisher=None, source=None, clip=None, realtime: bool = True):
        self.cfg = cfg
        self.rig = build_rig(cfg)
        if source is None:
            source, clip = build_source(cfg, clip, realtime=realtime)
        self.source, self.clip = source, clip
        check_rig(cfg, self.rig, [c.name for c in source.describe()])    # else silently wrong 3D
        self.detector = build_detector(cfg, clip, self.rig)
        self.reconstruct = Reconstructor.from_config(self.rig, cfg)
        self.tracker = Tracker.from_config(cfg)
        self.scorer = SessionScorer.from_config(cfg)   # training sessions: idle until one starts
        self.publisher = publisher
        fps = min((c.fps for c in source.describe() if c.fps), default=30.0)
        self.stats = LoopStats(self.rig.names, cfg.pipeline.warmup_frames,
                               sync_tolerance_ns=sync_tolerance_ns(cfg, fps),
                               sync_counts=getattr(source, "sync_counts", None))
        self.degrader = Degrader(cfg.pipeline.budget_ms)
        self.frames, self.scenes = Mailbox(), Mailbox()
        self.stop = threading.Event()
        self.first_done = threading.Event()
        self.novel: NovelViews | None = None
        self._throttle = Throttled()
        self.errors: list[str] = []
        self.on_processed = None        # called with each Processed on the main thread (bench, tools)
        self._gaps: collections.deque[int] = collections.deque(maxlen=15)   # ns between arrivals
        self._arrived_ns = 0
        self.period_ns = 0              # the median time between frame sets arriving
        self.caught_next = 0            # times the main thread waited for the next frame set
        self.realtime = realtime        # False (a replay as fast as it decodes): never wait for one
        self.acquire_alive = 0.0        # monotonic s the acquire thread last came back from the source
        self.source_done = threading.Event()     # a replay came to its end
        self._rendering = False
        # a new background file (appliance background capture) is drawn without a restart, and
        # one captured while the loop runs (appliance background refresh) is handed over
        self.background = BackgroundFile(cfg.render.background, cfg.resolve)
        self.refresh = BackgroundRefresh(cfg, self.rig, self.background, self.stop)

    # -- acquire ---------------------------------------------------------------
    def _acquire(self) -> None:
        while not self.stop.is_set():
            try:
                fs = self.source.read(timeout_s=0.5)
            except Exception as exc:  # a driver fault must not kill the loop: report, retry
                self._fault("acquire", exc)
                time.sleep(0.2)
                continue
            self.acquire_alive = time.monotonic()
            if fs is None:
                if getattr(self.source, "finished", False):
                    self.source_done.set()      # the loop stops once the last frame set is through
                    return
                continue
            # acquire = capture -> frame set in hand (sync, transfer; decode too for sources that
            # deliver pixels), not the wait. MJPEG frames decode in step(), only if not dropped.
            self.stats.arrived(fs.missing)
            self.stats.synced(fs)
            if len(fs.missing) == len(fs.cameras):
                continue        # no view: nothing to detect, and not a frame set processed
            self.stats.time("acquire", (time.monotonic_ns() - fs.capture_ns) / 1e6)
            now = time.monotonic_ns()
            if self._arrived_ns:
                self._gaps.append(now - self._arrived_ns)
                self.period_ns = int(sorted(self._gaps)[len(self._gaps) // 2])
            self._arrived_ns = now
            if self.frames.put((fs, now)):
                self.stats.drop()

    # -- detect -> reconstruct (main thread) ------------------------------------
    def step(self, fs) -> Processed:
        started = time.monotonic_ns()
        t0 = time.perf_counter()
        self.detector.read(fs)                                        # decode what detect reads
        td = time.perf_counter()
        dets = self.detector.detect_frameset(fs)                      # detect
        t1 = time.perf_counter()
        rec = self.reconstruct(dets, self.tracker.priors())           # reconstruct
        rec = self.tracker.update(rec, fs.capture_ns / 1e9)
        t2 = time.perf_counter()
        self.stats.time("decode", (td - t0) * 1e3)
        self.stats.time("detect", (t1 - td) * 1e3)
        self.stats.time("reconstruct", (t2 - t1) * 1e3)
        if self.publisher is not None:                                # publish (pose first)
            self.publisher.publish_pose(pose_message(self.cfg.box, fs, rec, self.rig.names))
        for msg in self.scorer.update(rec, fs.capture_ns / 1e9):      # score (after the pose)
            if self.publisher is not None:
                self.publisher.publish_session(msg)
        return Processed(fs, rec, started, dets)

    # -- render -> publish (render thread) --------------------------------------
    def _render(self) -> None:
        try:
            self.novel = NovelViews(self.cfg.render, load_background(self.cfg.render.background, self.cfg.resolve),
                                    bounds_mm=viewpoint_bounds(self.cfg, self.rig))
        except Exception as exc:
            self._fault("render", exc)
            self.stop.set()
            return
        while not self.stop.is_set():
            mesh = self.background.poll()
            if mesh is not None:
                self.novel.set_background(mesh)
            item = self.scenes.get(timeout=0.5)
            if item is None:
                continue
            self._rendering = True
            try:
                self._render_one(item)
            except Exception as exc:
                self._fault("render", exc)
            finally:
                self._rendering = False

    def _render_one(self, item: Processed) -> None:
        level = self.degrader.level
        t0 = time.perf_counter()
        only = self._watched()
        views = self.novel.render(item.rec, level, only=only)
        if self.cfg.render.backprojection and level == 0:
            cams = list(self.rig.cameras)
            read = [only is None or f"overlay-{c.name}" in only for c in cams]
            if any(read):
                images = item.fs.images(read)      # an unwatched camera's frame is not even decoded
                views += [(f"overlay-{n}", im) for n, im in self.novel.backproject(
                    item.rec, [c for c, r in zip(cams, read) if r], [im for im, r in zip(images, read) if r])]
        t1 = time.perf_counter()
        q = [cv2.IMWRITE_JPEG_QUALITY, self.cfg.render.jpeg_quality]
        for name, img in views:
            jpeg = cv2.imencode(".jpg", img, q)[1].tobytes()
            if self.publisher is not None:
                self.publisher.publish_view(name, jpeg, FrameMeta(
                    seq=item.fs.sequence, capture_ns=item.fs.capture_ns, publish_ns=0, view=name,
                    width=img.shape[1], height=img.shape[0]))
        t2 = time.perf_counter()
        self.stats.time("render", (t1 - t0) * 1e3)
        self.stats.time("publish", (t2 - t1) * 1e3)
        now = time.monotonic_ns()
        frame_ms = (now - item.started_ns) / 1e6
        # The render levels are judged on the render stage's own time: rendering less only
        # helps when rendering is what cannot keep the budget. A slow detect is already met by
        # dropping stale frame sets; degrading the render then only showed the display half
        # the frames at half size (bench pipeline: 166 views published for 322 poses).
        level = self.degrader.update((t2 - t0) * 1e3)
        self.stats.level = level
        self.stats.frame_done((now - item.fs.capture_ns) / 1e6, item.rec.bpe_px,
                              frame_ms > self.cfg.pipeline.budget_ms)
        self.first_done.set()

    def _watched(self) -> set[str] | None:
        """The views to render this frame set: those a display subscribes to (render.only_watched),
        or None for all (no Zenoh publisher, as in the benches' in-process runs)."""
        if not self.cfg.render.only_watched or not isinstance(self.publisher, Publisher):
            return None
        names = [vp.name for vp in self.novel.viewpoints]
        if self.cfg.render.backprojection:
            names += [f"overlay-{c.name}" for c in self.rig.cameras]
        only = self.publisher.watched(names)
        self.stats.unwatched += len(names) - len(only)
        return only

    def _fault(self, stage: str, exc: Exception) -> None:
        msg = f"{stage}: {type(exc).__name__}: {exc}"
        if len(self.errors) < 100:
            self.errors.append(msg)
        self.stats.note = msg[:200]
        self._throttle.warning(log, stage, "%s", msg)      # not 14 lines a second of the same

    def on_control(self, msg) -> None:
        """Apply a ControlMessage (a Zenoh thread); ControlRefused says why one cannot be."""
        if self.novel is None:
            raise ControlRefused(f"viewpoint {msg.name!r}: the renderer is not up yet; send it again")
        self.novel.set_viewpoint(msg.name, msg.eye, msg.target, msg.fov_deg)

    def on_background(self, req: BackgroundRequest) -> BackgroundStatus:
        """Start a background capture (a Zenoh thread; returns at once); ControlRefused says why not."""
        return self.refresh.request(req)

    def on_session_control(self, msg) -> None:
        """Start or stop a training session (a SessionControl, any thread): at the next frame set."""
        self.scorer.command(msg)

    def status(self) -> StatsMessage:
        snap = self.stats.snapshot(self.cfg.box, self.detector.provider)
        controls = self.publisher.control_counts() if isinstance(self.publisher, Publisher) else {}
        novel = self.novel
        viewpoints = {vp.name: {"eye": list(vp.eye), "target": list(vp.target), "fov_deg": vp.fov_deg}
                      for vp in (novel.viewpoints if novel is not None else self.cfg.render.viewpoints)}
        return StatsMessage(**snap, detector_passes=self.detector.counters(), controls=controls,
                            viewpoints=viewpoints, background=self.refresh.status())

    def _next_frameset(self):
        """The newest frame set; or, if it has waited so long that the next is due within
        ``pipeline.catch_next_ms`` (at most CATCH_NEXT_MAX_PERIOD of the frame period), the next one
        (the older counted as dropped)."""
        item = self.frames.get(timeout=0.2)
        if item is None:
            return None
        fs, arrived = item
        catch_ms = min(self.cfg.pipeline.catch_next_ms, CATCH_NEXT_MAX_PERIOD * self.period_ns / 1e6)
        if catch_ms > 0 and self.period_ns and self.realtime:
            left_ms = (arrived + self.period_ns - time.monotonic_ns()) / 1e6
            if 0 < left_ms <= catch_ms:
                newer = self.frames.get(timeout=(left_ms + 2.0) / 1e3)
                if newer is not None:
                    self.stats.drop()
                    self.caught_next += 1
                    fs = newer[0]
        return fs

    def _drain_render(self, timeout_s: float = 10.0) -> None:
        """At the end of a replay: let the render thread finish the last scene before stopping."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and self.novel is None and not self.stop.is_set():
            time.sleep(0.01)        # the render context is still being made
        while time.monotonic() < end and (self.scenes.pending or self._rendering):
            time.sleep(0.01)

    # -- the loop ----------------------------------------------------------------
    def run(self, duration_s: float | None = None, on_second=None) -> None:
        """Run until ``stop`` is set or ``duration_s`` passes; on_second(stats) once a second."""
        self.source.open()
        switch = sys.getswitchinterval()
        sys.setswitchinterval(self.cfg.pipeline.switch_interval_ms / 1e3)
        threads = [threading.Thread(target=self._acquire, name="acquire", daemon=True),
                   threading.Thread(target=self._render, name="render", daemon=True)]
        for t in threads:
            t.start()
        end = None if duration_s is None else time.monotonic() + duration_s
        next_tick = time.monotonic() + self.cfg.pipeline.stats_interval_s
        try:
            while not self.stop.is_set() and (end is None or time.monotonic() < end):
                fs = self._next_frameset()
                if fs is None and self.source_done.is_set():
                    self._drain_render()
                    break
                if fs is not None:
                    try:
                        done = self.step(fs)
                        if self.scenes.put(done):             # the render thread starts on it now
                            self.stats.drop()
                        self.detector.observe(done.rec)       # where to look next: off the latency path
                        self.refresh.offer(done)              # a background capture asked: its frame sets
                        if self.on_processed is not None:
                            self.on_processed(done)
                    except Exception as exc:
                        self._fault("detect/reconstruct", exc)
                if time.monotonic() >= next_tick:
                    next_tick += self.cfg.pipeline.stats_interval_s
                    if on_second is not None:
                        on_second(self.status())
        finally:
            self.stop.set()
            for t in threads:
                t.join(timeout=2.0)
            self.refresh.close()
            self.source.close()
            sys.setswitchinterval(switch)
            last = self.scorer.stop()                         # a session still running: its summary
            if last is not None and self.publisher is not None:
                self.publisher.publish_session(last)
            self.scorer.wait(10.0)                            # ... on disk before the daemon exits
