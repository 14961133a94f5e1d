"""A background capture while the loop runs (``<p>/<box>/background/capture``, ``appliance
background refresh``): the loop's own frame sets and detections, the stereo in a process of its own.

    Zenoh thread   request(req)   refused while one runs, or with no file to write; else collecting
    main thread    offer(done)    after a frame set: keeps it (its JPEGs, not decoded here), the
                                  graspers the loop detected in each view and those it
                                  reconstructed, projected into every view, every spacing_s
    worker thread  _work()        once they are all there: a spawned process at
                                  background.refresh_nice decodes, masks, takes the median, runs
                                  the stereo and writes a new GLB beside render.background; the
                                  file there is kept as <file>.prev, the new one renamed over it;
                                  the mesh goes to the render thread (BackgroundFile.offer), and
                                  the capture is done once the render thread has taken it

A process, not a thread: the stereo is tens of seconds of numpy whose Python between the calls
would hold the GIL and take the loop's cores at the loop's priority; a process at nice 19 gets
what the loop leaves. Spawned, not forked: a fork would copy the daemon's threads (Zenoh, EGL,
the decode pool) in the middle of whatever they hold. The cameras are not opened again: the
loop has them. A tool is masked where the loop found it; one it never saw stays in its frames,
so with the tools in the box keep them moving, or withdraw them (``tools_out``).
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from drivers.source import EncodedFrame

from appliance.config import ApplianceConfig
from appliance.errors import ControlRefused
from appliance.geometry.rig import Rig
from appliance.publish.schema import BackgroundRequest, BackgroundStatus
from appliance.reconstruct.background import job as bgjob
from appliance.render.background_file import BackgroundFile
from appliance.render.novel import load_background
from appliance.skeleton import GRASPER, JAW_A, JAW_B, WRIST

log = logging.getLogger("appliance.pipeline.background")

RUNNING = ("collecting", "reconstructing", "swapping")
COLLECT_GRACE_S = 20.0       # beyond frames x spacing_s, how long the loop may take to deliver them
HEAD_GROW = 0.5              # a projected head's box, grown by this share of its size on each side


def tools_in_view(rig: Rig, dets: list, rec) -> list[list[bgjob.Tool]]:
    """Per view the graspers to mask: the loop's detections in that view, and each reconstructed
    tool's keypoints projected into it (a view the detector did not look at still has it)."""
    out = [[bgjob.Tool(np.asarray(d.box, float), np.asarray(d.keypoints, float))
            for d in view if d.cls == GRASPER] for view in dets]
    for tool in rec.tools:
        X = np.asarray(tool.keypoints_mm, float)
        ok = np.isfinite(X).all(axis=1)
        if not ok[[JAW_A, JAW_B, WRIST]].any():
            continue
        uv = np.full((len(rig), len(X), 2), np.nan)
        uv[:, ok] = rig.project(X[ok])
        for v, cam in enumerate(rig.cameras):
            in_front = ok & ((X @ cam.R.T + cam.t)[:, 2] > 0)      # behind the camera projects anywhere
            head = uv[v, [JAW_A, JAW_B, WRIST]][in_front[[JAW_A, JAW_B, WRIST]]]
            if not len(head):
                continue
            lo, hi = head.min(axis=0), head.max(axis=0)
            grow = HEAD_GROW * (hi - lo)
            kp = np.where(in_front[:, None], uv[v], np.nan)
            out[v].append(bgjob.Tool(np.concatenate([lo - grow, hi + grow]), kp))
    return out


def install(new: Path, path: Path) -> Path | None:
    """Rename ``new`` over ``path``; the file there before is kept as ``<path>.prev`` (returned),
    put in place before ``path`` changes, so that at every moment both a background and its
    predecessor are on disk."""
    with open(new, "rb") as f:
        os.fsync(f.fileno())                 # on disk before it replaces the one that works
    prev = None
    if path.exists():
        prev = path.with_name(path.name + ".prev")
        tmp = path.with_name(f".{path.name}.prev.tmp")
        tmp.unlink(missing_ok=True)
        try:
            os.link(path, tmp)               # the same bytes under a second name, no copy
        except OSError:
            shutil.copy2(path, tmp)          # a file system without hard links
        os.replace(tmp, prev)
    os.replace(new, path)
    return prev


class BackgroundRefresh:
    """One background capture at a time for a running Pipeline (see the module's docstring)."""

    def __init__(self, cfg: ApplianceConfig, rig: Rig, watched: BackgroundFile, stop: threading.Event):
        self.cfg, self.rig, self.watched, self.stop = cfg, rig, watched, stop
        self._lock = threading.Lock()
        self._status = BackgroundStatus()
        self._asked = 0.0                    # monotonic s of the request running (or the last one)
        self._spacing_ns = 0
        self._last_ns: int | None = None
        self._frames: list[tuple[list, list]] = []
        self._have_all = threading.Event()
        self._worker: threading.Thread | None = None
        self.state = "idle"                  # read without the lock by offer(): one look per frame set

    def path(self) -> Path:
        spec = self.cfg.render.background
        if spec == "sim":
            raise ControlRefused("render.background is \"sim\": there is no background file to refresh; set "
                                 "render.background to a .glb file (`appliance background capture` writes "
                                 "the first one)")
        path = Path(self.cfg.resolve(spec))
        if path.suffix.lower() != ".glb":
            raise ControlRefused(f"render.background is {path.name}: a capture is written as GLB (mesh and "
                                 "texture in one file); name a .glb file")
        if not os.access(path.parent, os.W_OK):     # said now, not after a minute of stereo
            raise ControlRefused(f"the daemon may not write {path.parent} (render.background's folder); under "
                                 "the unit's ProtectSystem=strict put the file under /var/lib/easyvis")
        return path

    def request(self, req: BackgroundRequest) -> BackgroundStatus:
        """Start a capture (a Zenoh thread; returns at once); ControlRefused says why not."""
        path = self.path()
        with self._lock:
            if self.state in RUNNING:
                s = self._snapshot()
                raise ControlRefused(f"a background capture is already running ({s.state}, "
                                     f"{s.elapsed_s:.0f} s: {s.text}); wait for it to finish "
                                     "(status: background.state)")
            b = self.cfg.background
            frames = req.frames or b.frames
            spacing_s = b.spacing_s if req.spacing_s is None else req.spacing_s
            self._asked, self._spacing_ns, self._last_ns = time.monotonic(), int(spacing_s * 1e9), None
            self._frames, self._have_all = [], threading.Event()
            self._status = self._status.model_copy(update=dict(
                state="collecting", text=f"waiting for frame sets from the loop ({frames}, {spacing_s:g} s apart)",
                frames=0, frames_wanted=frames, tools_out=req.tools_out, seconds={}, triangles=0,
                path=str(path)))
            self.state = "collecting"
            self._worker = threading.Thread(target=self._work, args=(path, frames * spacing_s),
                                            name="background-refresh", daemon=True)
            self._worker.start()
            log.info("background capture asked: %d frame sets %g s apart, %s, into %s", frames, spacing_s,
                     "tools withdrawn (nothing masked)" if req.tools_out else "the loop's tools masked", path)
            return self._snapshot()

    def offer(self, done) -> None:
        """The loop's processed frame set (main thread): kept while a capture collects."""
        if self.state != "collecting":
            return
        with self._lock:
            fs, want = done.fs, self._status.frames_wanted
            if self.state != "collecting" or len(self._frames) >= want:
                return
            if self._last_ns is not None and fs.capture_ns - self._last_ns < self._spacing_ns:
                return
            self._last_ns = fs.capture_ns
            # the source's views are the rig's, in its order (build.check_rig)
            views = [None if f is None else f.jpeg if isinstance(f, EncodedFrame) else f.image for f in fs.frames]
            dets = done.dets if done.dets is not None else [[] for _ in views]
            tools = [[] for _ in views] if self._status.tools_out else tools_in_view(self.rig, dets, done.rec)
            self._frames.append((views, tools))
            n = len(self._frames)
            seen = "tools withdrawn" if self._status.tools_out else (
                f"{sum(d.cls == GRASPER for view in dets for d in view)} grasper detections and "
                f"{len(done.rec.tools)} reconstructed tools masked")
            self._status = self._status.model_copy(update=dict(
                frames=n, text=f"frame set {n}/{want} (seq {fs.sequence}, {seen})"))
            if n >= want:
                self._have_all.set()

    def status(self) -> BackgroundStatus | None:
        """The capture running or the last one; None if none was asked since start."""
        with self._lock:
            return None if self._status.state == "idle" else self._snapshot()

    def _snapshot(self) -> BackgroundStatus:
        elapsed = self._status.elapsed_s if self.state not in RUNNING else time.monotonic() - self._asked
        return self._status.model_copy(update={"elapsed_s": elapsed})

    def _set(self, **update) -> None:
        with self._lock:
            self._status = self._status.model_copy(update=update)
            self.state = self._status.state

    def _work(self, path: Path, collect_s: float) -> None:
        b = self.cfg.background
        deadline = self._asked + b.refresh_timeout_s
        seconds: dict[str, float] = {}
        try:
            collect_end = min(deadline, time.monotonic() + collect_s + COLLECT_GRACE_S)
            while not self._have_all.wait(0.2):
                if self.stop.is_set():
                    raise RuntimeError("the daemon is stopping")
                if time.monotonic() > collect_end:
                    with self._lock:
                        n, want = len(self._frames), self._status.frames_wanted
                    raise RuntimeError(f"only {n} of {want} frame sets came from the loop in "
                                       f"{time.monotonic() - self._asked:.0f} s: are the views coming? "
                                       "(status: views_now, missing_now)")
            with self._lock:
                frames, self._frames = self._frames, []
            seconds["collect"] = time.monotonic() - self._asked
            self._set(state="reconstructing", text="starting the reconstruction (a process of its own)")
            new = path.with_name(f".{path.stem}.new.glb")
            job = bgjob.Job(self.rig, b, [f[0] for f in frames], [f[1] for f in frames], str(new), b.refresh_nice)
            result = self._reconstruct(job, deadline)
            seconds.update(result["seconds"])
            t0 = time.monotonic()
            mesh = load_background(str(new), lambda p: p)      # what a restart would draw: it loads
            prev = install(new, path)
            seconds["write"] = seconds.get("write", 0.0) + time.monotonic() - t0
            self._set(state="swapping", text="written; waiting for the render thread to draw it",
                      triangles=result["triangles"], seconds={k: round(v, 2) for k, v in seconds.items()})
            taken = self.watched.offer(mesh)
            while not taken.wait(0.2):
                if self.stop.is_set() or time.monotonic() > deadline:
                    raise RuntimeError(f"{path} is written but the render thread did not take it "
                                       f"within {b.refresh_timeout_s:g} s; a restart draws it")
        except Exception as exc:  # reported in the status and the journal; the old background stays
            path.with_name(f".{path.stem}.new.glb").unlink(missing_ok=True)
            with self._lock:
                failures = self._status.failures + 1
            self._set(state="failed", text=f"background capture failed: {exc}", failures=failures,
                      elapsed_s=round(time.monotonic() - self._asked, 2))
            log.warning("background capture failed: %s; the previous background stays", exc)
            return
        with self._lock:
            refreshes = self._status.refreshes + 1
        elapsed = time.monotonic() - self._asked
        self._set(state="done", refreshes=refreshes, elapsed_s=round(elapsed, 2),
                  text=f"drawn: {result['triangles']} triangles from {result['views']} views in {elapsed:.1f} s")
        log.info("background capture drawn: %s, %d triangles from %d views in %.1f s (frame sets %.1f s, "
                 "stereo and mesh %.1f s at nice %d); the previous one kept as %s", path, result["triangles"],
                 result["views"], elapsed, seconds["collect"], seconds["reconstruct"], result["nice"],
                 prev or "(none)")

    def _reconstruct(self, job: bgjob.Job, deadline: float) -> dict:
        """Run ``job`` in a spawned process; its result, or RuntimeError with its reason."""
        ctx = multiprocessing.get_context("spawn")
        mine, theirs = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=bgjob.run, args=(job, theirs), name="background-capture", daemon=True)
        proc.start()
        theirs.close()                       # EOF here once the process is gone
        done = False
        try:
            while True:
                if self.stop.is_set():
                    raise RuntimeError("the daemon is stopping")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"not done within background.refresh_timeout_s "
                                       f"({self.cfg.background.refresh_timeout_s:g} s)")
                if not mine.poll(0.2):
                    continue
                try:
                    kind, body = mine.recv()
                except EOFError:
                    raise RuntimeError(f"the reconstruction process ended without a result "
                                       f"(exit code {proc.exitcode})") from None
                if kind == "progress":
                    self._set(text=body)
                elif kind == "done":
                    done = True
                    return body
                else:
                    raise RuntimeError(body)
        finally:
            mine.close()
            if not done:                     # stopping, timed out, failed: nothing to wait for
                proc.kill()
            proc.join(timeout=2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=2.0)

    def close(self, timeout_s: float = 5.0) -> None:
        """At the loop's end (``stop`` is set): the process killed, the worker gone."""
        worker = self._worker
        if worker is not None:
            worker.join(timeout=timeout_s)
