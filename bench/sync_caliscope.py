"""Frame-set grouping on a real recording's capture times: the caliscope session (4 cameras).

    .venv/bin/python bench/sync_caliscope.py [--dir ../shared/data/caliscope/post_optimization] [--json out.json]

Every frame's real capture time goes through the path a V4L2 camera's buffer takes in the
daemon: packed into a struct v4l2_buffer as DQBUF hands it back (monotonic, start of
exposure, the driver's sequence), unpacked, stamped (drivers.v4l2_ioctl.BufferClock), then
grouped into frame sets:

  software  SoftwareSync by capture time at each tolerance: sets formed, views missing, frames
            late, sets whose frames all share one of the recording's own sync_index, and the
            sync figures the live stats and doctor show (drivers.sync_meter.SyncMeter)
  hardware  HardwareSync by the recording's sync_index as if it were a trigger's pulse count,
            at each tolerance: frames taken out as not exposed with the others

and the cost of each step per frame or frame set (the live loop runs it on the acquire thread).
"""
from __future__ import annotations

import argparse
import csv
import json
import struct
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers import v4l2_ioctl as vio  # noqa: E402
from drivers.source import Frame, FrameSet  # noqa: E402
from drivers.sync import HardwareSync, SoftwareSync, make_frameset  # noqa: E402
from drivers.sync_meter import SyncMeter  # noqa: E402

MS = 1_000_000
S = 1_000_000_000
BOOT = 1_000 * S        # the recording's seconds moved onto a monotonic clock


def load(path: Path) -> dict[str, list[tuple[int, int]]]:
    """{camera: [(sync_index, capture_ns)]} in capture order."""
    out: dict[str, list[tuple[int, int]]] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            out.setdefault(f"cam_{row['cam_id']}", []).append(
                (int(row["sync_index"]), BOOT + round(float(row["frame_time"]) * 1e9)))
    return {c: sorted(v, key=lambda r: r[1]) for c, v in sorted(out.items())}


def as_buffers(times):
    """Each frame as the bytes DQBUF would fill in: [(camera, sync_index, 88 bytes)]."""
    out = []
    for cam, rows in times.items():
        for n, (index, t) in enumerate(rows):
            buf = vio.Buffer(n % 4, bytesused=200_000, flags=vio.BUF_FLAG_MAPPED | vio.BUF_FLAG_DONE
                             | vio.BUF_FLAG_TIMESTAMP_MONOTONIC | vio.BUF_FLAG_TSTAMP_SRC_SOE,
                             field=vio.FIELD_NONE, tv_sec=t // S, tv_usec=(t % S) // 1000, sequence=n,
                             length=1280 * 720 * 2)
            out.append((cam, index, bytes(vio.pack_buffer(buf))))
    return out


def stamp(buffers):
    """Unpack and stamp every buffer per camera; (frames in capture order, index of each, us/buffer)."""
    clocks: dict[str, vio.BufferClock] = {}
    frames, index = [], {}
    now = BOOT + 3600 * S
    t0 = time.perf_counter()
    for cam, idx, raw in buffers:
        buf = vio.unpack_buffer(raw)
        t, seq = clocks.setdefault(cam, vio.BufferClock()).stamp(buf, now, now)
        frames.append(Frame(cam, None, t, seq))
        index[(cam, seq)] = idx
    us = (time.perf_counter() - t0) / len(buffers) * 1e6
    frames.sort(key=lambda f: f.capture_ns)
    return frames, index, us


def software(frames, index, cams, tol_ms):
    sync = SoftwareSync(cams, tolerance_ns=round(tol_ms * MS))
    t0 = time.perf_counter()
    sets = sync.push_many(frames) + sync.flush()
    us = (time.perf_counter() - t0) / len(frames) * 1e6
    agree = sum(len({index[(f.camera, f.sequence)] for f in fs.frames if f is not None}) == 1 for fs in sets)
    fig = SyncMeter(cams, round(tol_ms * MS), window=len(sets))
    for fs in sets:
        fig.update(fs)
    f = fig.figures()
    return {"tolerance_ms": tol_ms, "sets": len(sets), "incomplete": sync.stats.incomplete,
            "views_missing": sum(len(fs.missing) for fs in sets), "late": sum(sync.stats.late.values()),
            "sets_of_one_sync_index": agree, "us_per_frame": round(us, 2),
            "figures": f.to_dict()}


def hardware(frames, index, cams, tol_ms, period_ns):
    pulses = [Frame(f.camera, None, f.capture_ns, index[(f.camera, f.sequence)]) for f in frames]
    sync = HardwareSync(cams, max_lag=2, tolerance_ns=round(tol_ms * MS), period_ns=period_ns)
    sets = sync.push_many(pulses) + sync.flush()
    return {"tolerance_ms": tol_ms, "sets": len(sets), "out_of_tolerance": dict(sync.stats.out_of_tolerance),
            "slips": sum(sync.stats.slips.values()), "views_missing": sum(len(fs.missing) for fs in sets)}


def meter_cost(views: int = 10, window: int = 300, reps: int = 3000) -> dict:
    """us per SyncMeter.update (one frame set of `views`) and ms per figures() on a full window."""
    cams = [f"cam{i}" for i in range(views)]
    meter = SyncMeter(cams, 8 * MS, window=window)
    sets: list[FrameSet] = [make_frameset(k, cams, [Frame(c, None, k * 33_333_333 + i * 1000, k)
                                                    for i, c in enumerate(cams)]) for k in range(reps)]
    t0 = time.perf_counter()
    for fs in sets:
        meter.update(fs)
    upd = (time.perf_counter() - t0) / reps * 1e6
    t0 = time.perf_counter()
    for _ in range(20):
        meter.figures()
    fig = (time.perf_counter() - t0) / 20 * 1e3
    return {"views": views, "window": window, "update_us": round(upd, 1), "figures_ms": round(fig, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=ROOT.parent / "shared" / "data" / "caliscope" / "post_optimization")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    path = args.dir / "calibration" / "extrinsic" / "timestamps.csv"
    if not path.exists():
        print(f"{path} not present", file=sys.stderr)
        return 2
    times = load(path)
    cams = list(times)
    frames, index, stamp_us = stamp(as_buffers(times))
    intervals = sorted(b[1] - a[1] for rows in times.values() for a, b in zip(rows, rows[1:]))
    period = intervals[len(intervals) // 2]
    result = {"frames": len(frames), "cameras": cams, "recording_sets": len({i for r in times.values() for i, _ in r}),
              "period_ms": round(period / MS, 2), "unpack_and_stamp_us_per_buffer": round(stamp_us, 2),
              "software": [software(frames, index, cams, t) for t in (5, 10, 20, 50, round(period / 2 / MS, 1))],
              "hardware": [hardware(frames, index, cams, t, period) for t in (2, 5, 10, 20)],
              "meter": [meter_cost(5), meter_cost(10)]}
    print(f"{result['frames']} frames, {len(cams)} cameras, {result['recording_sets']} sets in the recording, "
          f"period {result['period_ms']} ms; unpack+stamp {stamp_us:.2f} us a buffer")
    for r in result["software"]:
        f = r["figures"]
        per = " ".join(f"{c}={v['skew_ms']:+.3f}/{v['skew_p95_ms']:.2f}/{v['jitter_ms']:.2f}"
                       for c, v in f["cameras"].items())
        print(f"software tol {r['tolerance_ms']:5.1f} ms: {r['sets']} sets, {r['incomplete']} incomplete, "
              f"{r['views_missing']} views missing, {r['late']} late, {r['sets_of_one_sync_index']} of one "
              f"sync_index; skew med/p95/jitter ms {per}; dropped "
              f"{sum(v['dropped'] for v in f['cameras'].values())}, split "
              f"{sum(v['split'] for v in f['cameras'].values())}; warnings "
              f"{sorted({w['kind'] for w in f['warnings']})}; "
              f"{r['us_per_frame']} us a frame")
    for r in result["hardware"]:
        print(f"hardware tol {r['tolerance_ms']:5.1f} ms: {r['sets']} sets, out of tolerance "
              f"{sum(r['out_of_tolerance'].values())} {r['out_of_tolerance']}, slips {r['slips']}, "
              f"{r['views_missing']} views missing")
    for m in result["meter"]:
        print(f"SyncMeter, {m['views']} views, window {m['window']}: update {m['update_us']} us a frame set, "
              f"figures() {m['figures_ms']} ms")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
