"""A synthetic box: the daemon's own :class:`Publisher` putting generated views, poses and stats.

For the display's tests and its bench, where the daemon's detector and renderer would only
spend the CPU the measurement needs. Each view cycles through 64 frames made at start; each
carries its number in the cycle as a row of black and white blocks along the top
(:func:`read_seq`), so a page that shows a frame can say which one it is without the
gateway's help (the MJPEG side of the bench needs that). A box's frames are tinted by its
name, so two boxes' views do not look alike.

    python -m appliance.display.synthetic --listen tcp/127.0.0.1:7447 --box box0 --views 5
    python -m appliance.display.synthetic --connect tcp/127.0.0.1:7450 --box box1   (through a router)
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time

import cv2
import numpy as np

from appliance.config.models import Zenoh
from appliance.publish.publisher import Publisher
from appliance.publish.schema import FrameMeta, PoseMessage, StageStats, StatsMessage, ToolPose

SEQ_BITS = 12                 # the barcode: seq modulo 4096
CYCLE = 64                    # distinct frames per view, made once (encoding each costs ~1.4 ms)


def barcode(img: np.ndarray, seq: int) -> None:
    """Write ``seq % 2**SEQ_BITS`` along the top rows of ``img`` (in place): white block = 1."""
    h, w = img.shape[:2]
    bw, bh = w // SEQ_BITS, max(8, h // 24)
    for b in range(SEQ_BITS):
        img[:bh, b * bw:(b + 1) * bw] = 255 if (seq >> b) & 1 else 0


def read_seq(img: np.ndarray) -> int:
    """The inverse of :func:`barcode` on a decoded frame (BGR or grey)."""
    grey = img if img.ndim == 2 else img.mean(axis=2)
    h, w = grey.shape
    bw, bh = w // SEQ_BITS, max(8, h // 24)
    return sum(1 << b for b in range(SEQ_BITS) if grey[bh // 2, b * bw + bw // 2] > 127)


def make_frames(view: int, width: int, height: int, n: int = CYCLE, quality: int = 80,
                tint: int = 0) -> list[bytes]:
    """``n`` JPEGs of one view: a gradient, a disc that moves with the frame, the barcode."""
    y, x = np.mgrid[0:height, 0:width]
    base = np.dstack([x * 255 // max(1, width - 1), y * 255 // max(1, height - 1),
                      np.full_like(x, (40 * view + tint) % 256)]).astype(np.uint8)
    out = []
    for k in range(n):
        img = base.copy()
        a = 2 * math.pi * k / n
        c = (int(width / 2 + width / 4 * math.cos(a)), int(height / 2 + height / 4 * math.sin(a)))
        cv2.circle(img, c, max(4, height // 8), (255, 255, 255), -1)
        cv2.putText(img, f"view {view} #{k}", (10, height - 12), cv2.FONT_HERSHEY_SIMPLEX, height / 480,
                    (0, 0, 0), 2)
        barcode(img, k)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes())
    return out


def tool_pose(t: float, moving: bool) -> ToolPose:
    """One grasper; still: jaws 23.4 deg open, tips at z 12.5 and 13.5 mm (13.0 above the floor), 4 mm apart."""
    dz = 5.0 * math.sin(t) if moving else 0.0
    return ToolPose(track_id=1, keypoints_mm=[[10.0, 0.0, 12.5 + dz], [14.0, 0.0, 13.5 + dz],
                                              [12.0, -2.0, 30.0 + dz], [12.0, -5.0, 58.0 + dz]],
                    views_used=[["cam0", "cam1"]] * 4, bpe_px=[0.8, 0.9, 0.7, 1.1],
                    shaft_direction=[0.0, 0.1, 0.99], jaw_angle_deg=23.4 + (10 * math.sin(t) if moving else 0.0))


class SyntheticBox:
    """Publishes ``views`` views at ``fps`` (and a pose per frame set, stats once a second) until stopped."""

    def __init__(self, listen: str | None, box: str, prefix: str = "easyvis", views: int = 5, fps: float = 30.0,
                 width: int = 640, height: int = 480, moving_pose: bool = False,
                 connect: str | None = None) -> None:
        self.box, self.fps, self.moving, self.listen = box, fps, moving_pose, listen
        self.names = ["side", *[f"cam{i}" for i in range(1, views)]][:views]
        tint = sum(box.encode()) * 37
        self.frames = [make_frames(v, width, height, tint=tint) for v in range(views)]
        self.size = (width, height)
        self.controls: list = []
        self.published = 0
        self.stop = threading.Event()
        self.pub = Publisher(Zenoh(mode="peer", listen=[listen] if listen else [],
                                   connect=[connect] if connect else [], prefix=prefix), box,
                             status=self._stats, on_control=self.controls.append)
        self._t0 = time.monotonic()
        self._seq = 0

    def _stats(self) -> StatsMessage:
        up = time.monotonic() - self._t0
        return StatsMessage(box=self.box, uptime_s=up, frames_in=self._seq, frames_processed=self._seq,
                            frames_dropped=0, deadline_misses=0, degrade_level=0,
                            fps=self._seq / up if up > 0 else 0.0, latency=StageStats(median_ms=1.0, p99_ms=2.0),
                            stages={}, bpe_px=0.85, views_missing={n: 0 for n in self.names})

    def run(self, duration: float | None = None) -> None:
        period = 1.0 / self.fps
        next_t = time.monotonic()
        next_stats = next_t + 1.0
        end = None if duration is None else next_t + duration
        while not self.stop.is_set() and (end is None or time.monotonic() < end):
            cap = time.monotonic_ns()
            seq = self._seq
            self.pub.publish_pose(PoseMessage(box=self.box, seq=seq, capture_ns=cap,
                                              tools=[tool_pose(seq / self.fps, self.moving)], beans=[],
                                              bpe_px=0.85))
            for v, name in enumerate(self.names):
                self.pub.publish_view(name, self.frames[v][seq % CYCLE], FrameMeta(
                    seq=seq, capture_ns=cap, publish_ns=0, view=name, width=self.size[0], height=self.size[1]))
            self.published += 1
            self._seq += 1
            now = time.monotonic()
            if now >= next_stats:
                self.pub.publish_stats(self._stats())
                next_stats += 1.0
            next_t += period
            wait = next_t - time.monotonic()
            if wait > 0:
                self.stop.wait(wait)
            else:
                next_t = time.monotonic()
        self.pub.close()

    def start(self) -> threading.Thread:
        th = threading.Thread(target=self.run, name=f"synthetic-{self.box}", daemon=True)
        th.start()
        return th


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m appliance.display.synthetic", description=__doc__.splitlines()[0])
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    where.add_argument("--connect", help="Zenoh router to connect to instead")
    p.add_argument("--box", default="box0")
    p.add_argument("--prefix", default="easyvis")
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    p.add_argument("--moving-pose", action="store_true")
    p.add_argument("--duration", type=float, default=None)
    a = p.parse_args(argv)
    box = SyntheticBox(a.listen, a.box, a.prefix, a.views, a.fps, *a.size, moving_pose=a.moving_pose,
                       connect=a.connect)
    signal.signal(signal.SIGTERM, lambda *_: box.stop.set())
    print(f"synthetic box {a.box}: {a.views} views at {a.fps:g} fps on {a.listen or a.connect}", flush=True)
    try:
        box.run(a.duration)
    except KeyboardInterrupt:
        box.pub.close()
    print(f"published {box.published} frame sets", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
