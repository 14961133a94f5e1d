"""A session's summary on disk, for the instructor: one folder per session under
``<state>/sessions/<session id>/``:

- ``summary.json``: the stopped SessionMessage (schema.py), everything below in one file;
- ``summary.csv``: one row per metric, a column per tool (a spreadsheet opens it as is);
- ``events.csv``: one row per task event;
- ``tracks.csv``: every tip sample the metrics came from (t_s, tool, x, y, z; empty where unseen);
- ``paths.png``: the tip paths from above and from the side, with the cups and the events.

The plot is drawn with OpenCV, as everything the appliance draws.
"""
from __future__ import annotations

import csv
import os
from pathlib import Path

import cv2
import numpy as np

from appliance.config.score import Score
from appliance.publish.schema import SessionMessage

SUMMARY = "summary.json"
COLOURS = ((0, 110, 230), (200, 120, 0), (40, 160, 40), (160, 40, 160))   # BGR, per tool
PLACED, DROPPED, PICKED, LOST = (0, 150, 0), (0, 0, 210), (90, 90, 90), (0, 160, 230)

# rows of summary.csv: (field of ToolMetrics, label with unit)
METRIC_ROWS = (
    ("path_length_mm", "path length (mm)"), ("mean_speed_mm_s", "mean speed (mm/s)"),
    ("peak_speed_mm_s", "peak speed (mm/s)"), ("idle_time_s", "idle time (s)"),
    ("time_in_view_s", "time in view (s)"), ("time_out_of_view_s", "time out of view (s)"),
    ("economy_of_motion", "economy of motion (straight/path, pick-up to let-go)"),
    ("path_per_bean_mm", "path per bean placed (mm)"),
    ("normalised_jerk", "normalised jerk (median per transfer, dimensionless)"),
    ("depth_path_mm", "path along the shaft (mm)"), ("working_volume_cm3", "working volume (cm3)"),
    ("transfers", "transfers"), ("placed", "beans placed"), ("dropped", "beans dropped"),
    ("samples", "samples"))


def state_dir(cfg: Score) -> Path:
    """score.state_dir, else $STATE_DIRECTORY (systemd's StateDirectory=), else ~/.local/share/easyvis."""
    if cfg.state_dir:
        return Path(cfg.state_dir).expanduser()
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) if state else Path.home() / ".local" / "share" / "easyvis"


def write_summary(folder: Path, msg: SessionMessage, session, cfg: Score) -> Path:
    """Write the session's summary files into ``folder`` (made if needed); returns it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    msg = msg.model_copy(update={"summary_dir": str(folder)})
    tmp = folder / (SUMMARY + ".tmp")
    tmp.write_text(msg.model_dump_json(indent=2) + "\n")
    tmp.replace(folder / SUMMARY)
    write_csv(folder, msg)
    with open(folder / "tracks.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "tool", "x_mm", "y_mm", "z_mm"])
        for name in session.paths.names():
            t, tip, _ = session.path(name)
            for ti, p in zip(t, tip):
                w.writerow([f"{ti:.3f}", name, *(("", "", "") if not np.isfinite(p).all()
                                                 else (f"{v:.2f}" for v in p))])
    img = draw_paths(msg, session.segments([t.tool for t in msg.tools]), cfg)
    if not cv2.imwrite(str(folder / "paths.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{folder / 'paths.png'}: could not be written")
    return folder


def write_csv(folder: Path, msg: SessionMessage) -> None:
    """summary.csv (metrics by tool, then the task score) and events.csv."""
    with open(folder / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["metric", *(t.tool for t in msg.tools)])
        for key, label in METRIC_ROWS:
            w.writerow([label, *("" if getattr(t, key) is None else getattr(t, key) for t in msg.tools)])
        if msg.bimanual is not None:
            b = msg.bimanual
            w.writerow([f"speed correlation {b.tools[0]}-{b.tools[1]}", b.speed_correlation])
            w.writerow(["both moving (s)", b.simultaneous_motion_s])
            w.writerow(["path share", *b.path_share])
        for label, value in (("trainee", msg.trainee), ("task", msg.task), ("started (UTC)", msg.started_utc),
                             ("session time (s)", msg.elapsed_s), ("beans placed", msg.beans_placed),
                             ("drops", msg.drops), ("drops out of view", msg.drops_out_of_view),
                             ("let go out of view, not seen where", msg.lost),
                             ("last placement (s)", msg.last_placement_s),
                             ("low-pass (Hz)", msg.lowpass_hz)):
            w.writerow([label, "" if value is None else value])
    with open(folder / "events.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "event", "tool", "bean", "cup", "seen", "x_mm", "y_mm", "z_mm", "confirmed_s"])
        for e in msg.events:
            w.writerow([e.t_s, e.kind, e.tool, e.bean, "" if e.cup is None else e.cup, e.seen,
                        *(e.position_mm or ("", "", "")), "" if e.confirmed_s is None else e.confirmed_s])


def read_summary(path: Path) -> SessionMessage:
    """A summary.json (or the session folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / SUMMARY
    return SessionMessage.model_validate_json(path.read_text())


def sessions(state: Path) -> list[Path]:
    """Session folders with a summary under ``state``, oldest first (by name: they start with the date)."""
    root = Path(state) / "sessions"
    return sorted(p for p in root.glob("*") if (p / SUMMARY).exists()) if root.exists() else []


# -- the plot ---------------------------------------------------------------------------------
PANEL = (560, 400)          # px, each of the two views
MARGIN = 40


def _frame(points: np.ndarray, cups: list, axes: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Lower corner (2,) and scale (px/mm) that fit ``points`` and the cups in a panel."""
    pts = [points[:, axes]] if len(points) else []
    for c in cups:
        cx = np.array(c.center_mm)[list(axes)]
        r = np.array([c.radius_mm, c.radius_mm if axes[1] != 2 else c.height_mm])
        pts.append(np.array([cx - r * (1, 0 if axes[1] == 2 else 1), cx + r]))
    allp = np.concatenate(pts) if pts else np.array([[-50.0, -50.0], [50.0, 50.0]])
    lo, hi = allp.min(axis=0) - 10, allp.max(axis=0) + 10
    scale = min((PANEL[0] - 2 * MARGIN) / max(hi[0] - lo[0], 1), (PANEL[1] - 2 * MARGIN) / max(hi[1] - lo[1], 1))
    return lo, scale


def _px(p: np.ndarray, lo: np.ndarray, scale: float) -> np.ndarray:
    """mm (K, 2) -> panel px (K, 2), y up."""
    q = (p - lo) * scale
    return np.stack([MARGIN + q[:, 0], PANEL[1] - MARGIN - q[:, 1]], axis=1)


def _panel(title: str, axes: tuple[int, int], segs: dict, msg: SessionMessage, cfg: Score) -> np.ndarray:
    img = np.full((PANEL[1], PANEL[0], 3), 255, np.uint8)
    allp = np.concatenate([s.tip_mm for ss in segs.values() for s in ss]) if any(segs.values()) else np.zeros((0, 3))
    lo, scale = _frame(allp, cfg.cups, axes)
    for c in cfg.cups:                       # cups: a circle from above, the wall's outline from the side
        cx = np.array(c.center_mm, float)
        if axes == (0, 1):
            centre = _px(cx[None, :2], lo, scale)[0]
            cv2.circle(img, tuple(int(v) for v in centre), int(c.radius_mm * scale), (150, 150, 150), 1, cv2.LINE_AA)
        else:
            a = _px(np.array([[cx[0] - c.radius_mm, cx[2]]]), lo, scale)[0]
            b = _px(np.array([[cx[0] + c.radius_mm, cx[2] + c.height_mm]]), lo, scale)[0]
            cv2.rectangle(img, (int(a[0]), int(b[1])), (int(b[0]), int(a[1])), (150, 150, 150), 1, cv2.LINE_AA)
    for k, (name, ss) in enumerate(segs.items()):
        col = COLOURS[k % len(COLOURS)]
        for s in ss:                         # one line per segment: a gap shows as a gap
            pts = _px(s.tip_mm[:, list(axes)], lo, scale).round().astype(np.int32)
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, col, 1, cv2.LINE_AA)
    for e in msg.events:
        if e.position_mm is None:
            continue
        q = tuple(int(v) for v in _px(np.array(e.position_mm)[list(axes)][None], lo, scale)[0])
        if e.kind == "placed":
            cv2.circle(img, q, 5, PLACED, -1 if e.seen else 2, cv2.LINE_AA)
        elif e.kind == "dropped":
            cv2.drawMarker(img, q, DROPPED, cv2.MARKER_TILTED_CROSS, 12, 2, cv2.LINE_AA)
        elif e.kind == "lost":
            cv2.drawMarker(img, q, LOST, cv2.MARKER_TRIANGLE_UP, 10, 2, cv2.LINE_AA)
        else:
            cv2.circle(img, q, 3, PICKED, 1, cv2.LINE_AA)
    bar = 50.0 * scale                       # a 50 mm scale bar
    y = PANEL[1] - 14
    cv2.line(img, (MARGIN, y), (MARGIN + int(bar), y), (0, 0, 0), 2)
    cv2.putText(img, "50 mm", (MARGIN + int(bar) + 6, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    names = "xyz"
    cv2.putText(img, f"{title} ({names[axes[0]]} right, {names[axes[1]]} up)", (MARGIN, 22),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (0, 0), (PANEL[0] - 1, PANEL[1] - 1), (200, 200, 200), 1)
    return img


def draw_paths(msg: SessionMessage, segs: dict, cfg: Score) -> np.ndarray:
    """(H, W, 3) BGR: the tip paths from above (x, y) and from the side (x, z), a legend and the score."""
    top = _panel("from above", (0, 1), segs, msg, cfg)
    side = _panel("from the side", (0, 2), segs, msg, cfg)
    head = np.full((92, 2 * PANEL[0], 3), 255, np.uint8)
    font, small = cv2.FONT_HERSHEY_SIMPLEX, 0.45
    text = (f"{msg.trainee or 'trainee'} - {msg.task} - {msg.started_utc} - {msg.elapsed_s:.1f} s: "
            f"{msg.beans_placed} placed, {msg.drops} dropped ({msg.drops_out_of_view} out of view)")
    cv2.putText(head, text, (10, 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    x = 10
    for k, t in enumerate(msg.tools):                  # the tools, one colour each
        label = f"{t.tool}: path {t.path_length_mm / 10:.1f} cm, idle {t.idle_time_s:.1f} s"
        cv2.line(head, (x, 44), (x + 24, 44), COLOURS[k % len(COLOURS)], 2)
        cv2.putText(head, label, (x + 30, 48), font, small, (0, 0, 0), 1, cv2.LINE_AA)
        x += 60 + cv2.getTextSize(label, font, small, 1)[0][0]
    x = 10                                             # the markers
    for kind, label in (("placed", "placed (ring: hidden in the cup, where let go)"),
                        ("dropped", "dropped"), ("lost", "let go out of view (last seen)"),
                        ("picked", "picked up (where it lay)")):
        if kind == "placed":
            cv2.circle(head, (x + 6, 70), 5, PLACED, -1, cv2.LINE_AA)
        elif kind == "dropped":
            cv2.drawMarker(head, (x + 6, 70), DROPPED, cv2.MARKER_TILTED_CROSS, 12, 2, cv2.LINE_AA)
        elif kind == "lost":
            cv2.drawMarker(head, (x + 6, 70), LOST, cv2.MARKER_TRIANGLE_UP, 10, 2, cv2.LINE_AA)
        else:
            cv2.circle(head, (x + 6, 70), 3, PICKED, 1, cv2.LINE_AA)
        cv2.putText(head, label, (x + 16, 74), font, small, (0, 0, 0), 1, cv2.LINE_AA)
        x += 40 + cv2.getTextSize(label, font, small, 1)[0][0]
    return np.vstack([head, np.hstack([top, side])])


def format_summary(msg: SessionMessage) -> str:
    """A session's score as text, for the terminal."""
    lines = [f"session {msg.session_id} ({msg.state}): trainee {msg.trainee or '-'}, task {msg.task}, "
             f"started {msg.started_utc}, {msg.elapsed_s:.1f} s",
             f"  beans placed {msg.beans_placed}, drops {msg.drops} ({msg.drops_out_of_view} out of view)"
             + (f", {msg.lost} let go out of view" if msg.lost else "")
             + (f", last placement at {msg.last_placement_s:.1f} s" if msg.last_placement_s is not None else "")]
    if msg.tools:
        width = max(len(label) for _, label in METRIC_ROWS)
        lines.append(f"  {'':<{width}}  " + "  ".join(f"{t.tool:>10}" for t in msg.tools))
        for key, label in METRIC_ROWS:
            vals = [getattr(t, key) for t in msg.tools]
            lines.append(f"  {label:<{width}}  " + "  ".join(
                f"{'-':>10}" if v is None else f"{v:>10.4g}" if isinstance(v, float) else f"{v:>10}" for v in vals))
    if msg.bimanual is not None:
        b = msg.bimanual
        r = "-" if b.speed_correlation is None else f"{b.speed_correlation:.2f}"
        lines.append(f"  both tools ({', '.join(b.tools)}): speed correlation {r}, both moving "
                     f"{b.simultaneous_motion_s:.1f} of {b.common_time_s:.1f} s, path share "
                     f"{' : '.join(f'{100 * x:.0f}' for x in b.path_share)}")
    if msg.summary_dir:
        lines.append(f"  files: {msg.summary_dir}")
    if msg.note:
        lines.append(f"  note: {msg.note}")
    return "\n".join(lines)
