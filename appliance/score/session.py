"""A training session: what one trainee did at one task, scored from the tracked poses.

``Session.update(rec, t_s)`` takes each tracked ``Reconstruction`` and its frame set's time;
it keeps every tool's jaw-tip midpoint (the *tip*) and feeds the task's event detector
(events.py). ``Session.message()`` scores what it has so far (motion.py) as a
``SessionMessage``, the same document live on ``<p>/<box>/session`` and, once stopped, in the
summary file.

A tool is named by the trocar port it came through (``port<i>``, ``reconstruct.ports[i]``),
so that it keeps its name when it leaves the view and a new track picks it up; without
ports, by its track (``track<id>``). A tool held by the tracker through a dropout is not
seen: its frozen pose adds nothing.

``SessionScorer`` is the pipeline's handle: start and stop commands arrive from any thread
and are applied at the next frame set, so a session's times are frame-set times.
"""
from __future__ import annotations

import collections
import copy
import datetime
import logging
import queue
import re
import threading
from pathlib import Path

import numpy as np

from appliance.config.score import Score
from appliance.publish.schema import (BimanualMetrics, SessionControl, SessionEvent, SessionMessage,
                                      ToolMetrics)
from appliance.reconstruct.reconstructor import Reconstruction
from appliance.score import motion
from appliance.score.events import BeanSeen, BeanTask, ToolSeen
from appliance.score.paths import Paths
from appliance.skeleton import JAW_A, JAW_B, WRIST

log = logging.getLogger(__name__)

PORT_MATCH_MM = 1.0
REACQUIRE_S = 2.0         # a new track without a port may be a tool lost this recently
REACQUIRE_MM = 20.0       # ... and this near where it was lost,
REACQUIRE_MM_S = 300.0    # ... plus what a hand moves in the time (a carry is 100-200 mm/s)


def _r(x, nd: int = 3):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


class Session:
    """One session's samples, events and score."""

    def __init__(self, cfg: Score, box: str, trainee: str, task: str, session_id: str,
                 t0_s: float, started_utc: str, ports=()):
        self.cfg, self.box = cfg, box
        self.trainee, self.task, self.session_id = trainee, task, session_id
        self.t0_s, self.started_utc = t0_s, started_utc
        self.ports = np.asarray(ports, float).reshape(-1, 3)
        self.task_events = BeanTask(cfg)
        self.events: list[SessionEvent] = []
        self.paths = Paths()                                   # every tool's tip, frame set by frame set
        self._port_of_track: dict[int, int] = {}
        self._last: dict[str, tuple[float, np.ndarray]] = {}      # tool -> (s, tip) last seen
        self.elapsed_s = 0.0

    # -- feeding ---------------------------------------------------------------------------
    def tool_name(self, port_mm: np.ndarray, track_id: int) -> str:
        """``port<i>`` for the port this frame set's reconstruction put the tool in (a track may
        pass from one tool to another as they cross), else the port its track was last in, else
        ``track<id>``."""
        if len(self.ports) and np.isfinite(port_mm).all():
            d = np.linalg.norm(self.ports - port_mm, axis=1)
            if d.min() <= PORT_MATCH_MM:
                k = int(np.argmin(d))
                if track_id not in self._port_of_track:
                    self._merge(track_id, k)
                self._port_of_track[track_id] = k
        k = self._port_of_track.get(track_id)
        return f"port{k}" if k is not None else f"track{track_id}"

    def _merge(self, track_id: int, k: int) -> None:
        """The frames before a track's port was known (a tool coming in) are that port's too."""
        self.paths.merge(f"track{track_id}", f"port{k}")
        hand = self.task_events.hands.pop(f"track{track_id}", None)
        if hand is not None:
            self.task_events.hands.setdefault(f"port{k}", hand)

    def _reacquire(self, tip: np.ndarray, s: float, taken: set[str]) -> int | None:
        """The port of a tool lost within REACQUIRE_S while holding a bean that a new track
        without a port can be (its tip no further than a hand moves in the time): after a
        dropout the tracker starts a new track, and it may be a while before its port is
        measured; the bean it carries must not be picked up a second time."""
        best, dist = None, np.inf
        for name, (last_s, last_tip) in self._last.items():
            hand = self.task_events.hands.get(name)
            if (not name.startswith("port") or name in taken or not 0 < s - last_s <= REACQUIRE_S
                    or hand is None or hand.state != "holding"):
                continue
            d = float(np.linalg.norm(tip - last_tip))
            if d <= REACQUIRE_MM + REACQUIRE_MM_S * (s - last_s) and d < dist:
                best, dist = int(name[4:]), d
        return best

    def update(self, rec: Reconstruction, t_s: float) -> list[SessionEvent]:
        """Take one tracked frame set at time t_s (the clock the session started on, s)."""
        s = t_s - self.t0_s
        i = self.paths.frame(s)
        self.elapsed_s = s
        now = []
        for tool in rec.tools:
            jaws = tool.keypoints_mm[[JAW_A, JAW_B]]
            if tool.held or not np.isfinite(jaws).all():
                continue
            now.append([self.tool_name(tool.port_mm, tool.track_id), tool, jaws.mean(axis=0)])
        taken = {name for name, _, _ in now if name.startswith("port")}
        for row in now:
            if row[0].startswith("track") and row[1].track_id not in self._port_of_track:
                k = self._reacquire(row[2], s, taken)
                if k is not None:
                    self._merge(row[1].track_id, k)
                    self._port_of_track[row[1].track_id] = k
                    row[0] = f"port{k}"
                    taken.add(row[0])
        tools: dict[str, ToolSeen] = {}
        for name, tool, tip in now:
            if name in tools:                   # a second tool through the same port: its track
                name = f"track{tool.track_id}"
            jaws = tool.keypoints_mm[[JAW_A, JAW_B]]
            tools[name] = ToolSeen(tip, tool.keypoints_mm[WRIST], float(np.linalg.norm(jaws[0] - jaws[1])))
            self.paths.put(name, i, tip, np.asarray(tool.shaft_dir, float))
            self._last[name] = (s, tip)
        beans = [BeanSeen(b.track_id, np.asarray(b.position_mm, float), b.held)
                 for b in rec.beans]
        new = self.task_events.update(s, tools, beans)
        self.events += new
        return new

    def freeze(self) -> Session:
        """A copy to score on another thread while this one goes on (the samples are shared, not
        copied: what comes later is past the copy's end)."""
        f = copy.copy(self)
        f.paths, f.events = self.paths.view(), list(self.events)
        return f

    def finish(self) -> list[SessionEvent]:
        new = self.task_events.finish(self.elapsed_s)
        self.events += new
        return new

    # -- scoring ---------------------------------------------------------------------------
    def path(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One tool's samples: t_s (N,), tip_mm (N, 3), axis (N, 3); NaN where not seen."""
        return self.paths.get(name)

    def segments(self, names=None) -> dict[str, list[motion.Segment]]:
        """Each tool's (or those named) gap-free, low-passed segments (motion.py)."""
        dt = motion.frame_interval(self.paths.t_s)
        out = {}
        for name in (self.paths.names() if names is None else names):
            t, tip, axis = self.path(name)
            out[name] = motion.segments(t, tip, axis, self.cfg.max_gap_s, self.cfg.lowpass_hz, dt,
                                        self.cfg.max_speed_mm_s)
        return out

    def _transfers(self, name: str) -> list[tuple[float, float]]:
        """(picked up, let go) times of this tool's completed transfers."""
        picks = sorted(e.t_s for e in self.events if e.tool == name and e.kind == "picked_up")
        gos = sorted(e.t_s for e in self.events if e.tool == name and e.kind in ("placed", "dropped"))
        out = []
        for t0 in picks:
            after = [t1 for t1 in gos if t1 > t0]
            if after:
                out.append((t0, after[0]))
        return out

    def tool_metrics(self, name: str, segs: list[motion.Segment], dt: float) -> ToolMetrics:
        c = self.cfg
        t, tip, _ = self.path(name)
        seen = np.isfinite(tip).all(axis=1)
        gaps = np.minimum(np.diff(t, append=t[-1] + dt if len(t) else 0), c.max_gap_s)
        in_view = float(gaps[seen].sum())
        pl = motion.path_length(segs)
        moving_s = sum(s.duration_s for s in segs)
        transfers = self._transfers(name)
        straight, along, jerks = 0.0, 0.0, []
        for t0, t1 in transfers:
            seg = motion.containing(segs, t0, t1)
            if seg is None:
                continue
            a = seg.tip_mm[np.searchsorted(seg.t_s, t0)]
            b = seg.tip_mm[min(np.searchsorted(seg.t_s, t1), len(seg.t_s) - 1)]
            straight += float(np.linalg.norm(b - a))
            along += seg.path_mm(t0, t1)
            j = motion.normalised_jerk(seg, t0, t1)
            if j is not None:
                jerks.append(j)
        placed = sum(1 for e in self.events if e.tool == name and e.kind == "placed")
        dropped = sum(1 for e in self.events if e.tool == name and e.kind == "dropped")
        port = None
        if name.startswith("port") and name[4:].isdigit() and int(name[4:]) < len(self.ports):
            port = [float(v) for v in self.ports[int(name[4:])]]
        peak = max((float(s.speed_mm_s.max()) for s in segs), default=None)
        return ToolMetrics(
            tool=name, port_mm=port, samples=int(seen.sum()), time_in_view_s=round(in_view, 3),
            time_out_of_view_s=round(max(self.elapsed_s - in_view, 0.0), 3),
            path_length_mm=round(pl, 2), mean_speed_mm_s=_r(pl / moving_s if moving_s > 0 else None, 2),
            peak_speed_mm_s=_r(peak, 2),
            idle_time_s=round(motion.idle_time(segs, c.idle_speed_mm_s, c.idle_min_s), 3),
            depth_path_mm=round(motion.depth_path(segs), 2),
            working_volume_cm3=round(motion.working_volume(segs), 3), transfers=len(transfers),
            economy_of_motion=_r(straight / along if along > 0 else None),
            path_per_bean_mm=_r(pl / placed if placed else None, 2),
            normalised_jerk=_r(float(np.median(jerks)) if jerks else None, 1),
            placed=placed, dropped=dropped)

    def message(self, state: str = "running", summary_dir: str = "") -> SessionMessage:
        """The session's score so far."""
        dt = motion.frame_interval(self.paths.t_s)
        segs = self.segments()
        tools = [self.tool_metrics(n, s, dt) for n, s in segs.items()]
        acting = {e.tool for e in self.events}
        short = [m for m in tools if m.time_in_view_s < self.cfg.min_tool_s and m.tool not in acting]
        tools = [m for m in tools if m not in short]
        note = (f"{len(short)} short tracks left out ({sum(m.time_in_view_s for m in short):.1f} s in view "
                f"in all; score.min_tool_s)" if short else "")
        bim = None
        if len(tools) >= 2:           # the two tools that moved most (a phantom track moves little)
            a, b = sorted(m.tool for m in sorted(tools, key=lambda m: -m.path_length_mm)[:2])
            m = motion.bimanual(segs[a], segs[b], dt, self.cfg.idle_speed_mm_s)
            bim = BimanualMetrics(tools=[a, b], common_time_s=round(m.common_time_s, 3),
                                  speed_correlation=_r(m.speed_correlation),
                                  simultaneous_motion_s=round(m.simultaneous_motion_s, 3),
                                  path_share=[round(x, 4) for x in m.path_share],
                                  path_difference_mm=round(m.path_difference_mm, 2))
        events = sorted(self.events, key=lambda e: e.t_s)
        placed = [e for e in events if e.kind == "placed"]
        drops = [e for e in events if e.kind == "dropped"]
        out_of_cups = sum(1 for e in events if e.kind == "picked_up" and e.cup is not None)
        return SessionMessage(
            box=self.box, state=state, session_id=self.session_id, trainee=self.trainee, task=self.task,
            started_utc=self.started_utc, elapsed_s=round(self.elapsed_s, 3),
            beans_placed=len(placed) - out_of_cups, placements=len(placed), drops=len(drops),
            drops_out_of_view=sum(1 for e in drops if not e.seen), lost=sum(1 for e in events if e.kind == "lost"),
            last_placement_s=placed[-1].t_s if placed else None, events=events, tools=tools,
            bimanual=bim, lowpass_hz=self.cfg.lowpass_hz, summary_dir=summary_dir, note=note)


def session_id(trainee: str, task: str, when: datetime.datetime) -> str:
    """``20260101-093000-<trainee>-<task>``, letters, digits and '-' only."""
    def slug(s: str) -> str:
        return re.sub(r"[^A-Za-z0-9]+", "-", s).strip("-")[:32] or "x"
    return f"{when:%Y%m%d-%H%M%S}-{slug(trainee or 'trainee')}-{slug(task or 'task')}"


class SessionScorer:
    """Sessions in the pipeline: ``command(msg)`` from any thread, ``update(rec, t_s)`` on the
    main thread after tracking, returning the SessionMessages to publish (none most frame
    sets; one once per ``publish_interval_s`` and at every event; a stopped one with the path
    of its summary).

    With ``background``, the running score is computed on a thread of its own and handed back
    at a later update: it costs O(samples) (50 ms for two tools after 30 min at 30 fps,
    docs/results.md), which the loop's frame budget cannot give once a second. The stopped
    score is computed where stop() is called."""

    def __init__(self, cfg: Score, box: str, ports=(), state_dir: Path | None = None, write=None,
                 background: bool = False):
        self.cfg, self.box, self.ports = cfg, box, ports
        self.state_dir = state_dir
        self.write = write                      # write(session, message) -> folder, or None: no files
        self.session: Session | None = None
        self.commands: collections.deque[SessionControl] = collections.deque()
        self._published_s = -np.inf
        self._t_s: float | None = None
        self.last: SessionMessage | None = None
        self.finished: Session | None = None    # the session stopped last (its samples: the lab's)
        self.background = background
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._scored: collections.deque[SessionMessage] = collections.deque()
        self._worker: threading.Thread | None = None
        self._due = False
        self._writer: threading.Thread | None = None

    @classmethod
    def from_config(cls, cfg) -> SessionScorer:
        """From an ApplianceConfig: its score section, the box, the trocar ports; summaries to
        the state directory (report.py)."""
        from appliance.score import report

        return cls(cfg.score, cfg.box, cfg.reconstruct.ports, report.state_dir(cfg.score),
                   report.write_summary, background=True)

    def command(self, msg: SessionControl) -> None:
        """Start or stop (any thread): applied at the next frame set."""
        self.commands.append(msg)

    def update(self, rec: Reconstruction, t_s: float) -> list[SessionMessage]:
        self._t_s = t_s
        out = []
        while self.commands:
            out += self._apply(self.commands.popleft(), t_s)
        if self.session is None:
            return out
        events = self.session.update(rec, t_s)
        if self.session.elapsed_s >= self.cfg.max_duration_s:
            log.warning("session %s ran %.0f s (score.max_duration_s): stopped", self.session.session_id,
                        self.session.elapsed_s)
            return out + [self.stop()]
        if events or t_s - self._published_s >= self.cfg.publish_interval_s:
            self._published_s, self._due = t_s, True
        if self._due:
            self._due = not self._score(self.session)
        while self._scored:                     # scored on the worker: still this session's?
            m = self._scored.popleft()
            if m.session_id == self.session.session_id:
                self.last = m
                out.append(m)
        return out

    def _score(self, session: Session) -> bool:
        """Score the running session now, or hand a frozen copy to the worker; False if the
        worker is still busy with the last one (try again next frame set)."""
        if not self.background:
            self._scored.append(session.message("running"))
            return True
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name="score", daemon=True)
            self._worker.start()
        try:
            self._jobs.put_nowait(session.freeze())
        except queue.Full:
            return False
        return True

    def _work(self) -> None:
        while True:
            snap = self._jobs.get()
            try:
                self._scored.append(snap.message("running"))
            except Exception:               # a bad score must not end the worker
                log.exception("session %s: the running score failed", snap.session_id)

    def _apply(self, msg: SessionControl, t_s: float) -> list[SessionMessage]:
        out = []
        if msg.action == "start" and self.session is not None and msg.session_id == self.session.session_id:
            return out                          # the same start again (a client resending): running
        if self.session is not None:
            out.append(self.stop())
        if msg.action == "start":
            now = datetime.datetime.now(datetime.timezone.utc)
            sid = msg.session_id or session_id(msg.trainee, msg.task, now)
            self.session = Session(self.cfg, self.box, msg.trainee, msg.task, sid, t_s,
                                   now.isoformat(timespec="seconds"), self.ports)
            self._published_s = -np.inf
            log.info("session %s started: trainee %r, task %r", sid, msg.trainee, msg.task)
        return out

    def stop(self) -> SessionMessage | None:
        """Stop the running session: decide what is pending, score it, write its summary (with
        ``background``, on a thread: half a second for 30 min of two tools; ``wait()`` for it)."""
        s, self.session = self.session, None
        if s is None:
            return None
        s.finish()
        self.finished = s
        msg = s.message("stopped")
        if self.write is not None and self.state_dir is not None:
            folder = self.state_dir / "sessions" / s.session_id
            msg = msg.model_copy(update={"summary_dir": str(folder)})
            if self.background:
                self.wait()
                self._writer = threading.Thread(target=self._write, args=(folder, msg, s),
                                                name="score-summary")      # not a daemon: finishes at exit
                self._writer.start()
            elif not self._write(folder, msg, s):
                msg = msg.model_copy(update={"summary_dir": "", "note": f"summary not written to {folder}"})
        log.info("session %s stopped: %d placed, %d dropped, %.1f s", s.session_id, msg.beans_placed,
                 msg.drops, msg.elapsed_s)
        self.last = msg
        return msg

    def _write(self, folder: Path, msg: SessionMessage, session: Session) -> bool:
        try:
            self.write(folder, msg, session, self.cfg)
            return True
        except OSError as exc:
            log.error("session %s: summary not written to %s: %s", session.session_id, folder, exc)
            return False

    def wait(self, timeout_s: float | None = None) -> None:
        """Until the last summary is on disk."""
        if self._writer is not None:
            self._writer.join(timeout_s)
