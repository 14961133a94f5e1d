"""``appliance calibrate``: print a board, or calibrate the rig from recorded board views.

    appliance calibrate board --board board.toml --out board.png [--dpi 300]
    appliance calibrate --videos DIR --board board.toml --out rig.toml [--intrinsics given.toml]

Wire it in with ``register(subparsers)``; each action returns an exit code
(0 good, 1 written but not good enough: the report says why). Bad input raises
an ApplianceError, which the appliance's main() prints without a traceback.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``calibrate`` (with its ``board`` action) to an argparse subparsers object."""
    c = subparsers.add_parser(
        "calibrate", help="calibrate the camera rig from views of a ChArUco board",
        description="Calibrate intrinsics and extrinsics of all cameras from recorded views of a "
                    "ChArUco board. Film the board moving through every camera's view, then "
                    "lying flat on the box floor (it sets the world frame: origin at its corner, "
                    "z up, mm).")
    c.add_argument("--videos", help="folder: a recorded session, caliscope's cam_N.mp4 + "
                                    "timestamps.csv, or one synchronised video per camera")
    c.add_argument("--board", help="board TOML (ours or caliscope's charuco.toml)")
    c.add_argument("--out", default="rig.toml", help="rig TOML to write (default rig.toml)")
    c.add_argument("--intrinsics", help="rig TOML whose K and distortion are used as given "
                                        "(ours, caliscope's config.toml, anipose)")
    c.add_argument("--refine-intrinsics", action="store_true",
                   help="adjust intrinsics in the bundle adjustment too (for synchronised "
                        "cameras and a board held still; motion between exposures is fitted otherwise)")
    c.add_argument("--reference", help="camera whose board view sets the world frame (default the first)")
    c.add_argument("--origin-sync", type=int, help="frame set (sync index) with the board on the floor "
                                                  "(default: the reference camera's first good view)")
    c.add_argument("--every", type=int, default=1, help="use every N-th frame set (default 1)")
    c.add_argument("--max-sets", type=int, default=0, help="stop after this many frame sets (0: all)")
    c.add_argument("--report", help="also write the report to this text file")
    c.set_defaults(func=cmd_calibrate)
    sub = c.add_subparsers(dest="calibrate_action", metavar="ACTION")
    b = sub.add_parser("board", help="write a printable board image at true scale")
    b.add_argument("--board", dest="board_file", help="board TOML (default: the built-in 5 x 7 board)")
    b.add_argument("--out", dest="image_out", default="board.png")
    b.add_argument("--dpi", type=float, default=300.0)
    b.add_argument("--margin-mm", type=float, default=10.0)
    b.set_defaults(func=cmd_board)
    return c


def cmd_board(args) -> int:
    from appliance.config.board import Board
    from appliance.tools.calibrate.board import BoardDetector, load_board, write_png

    board = load_board(args.board_file) if args.board_file else Board()
    det = BoardDetector(board)
    img = det.image(args.dpi, args.margin_mm)
    write_png(args.image_out, img, args.dpi)
    mm = [s * 25.4 / args.dpi for s in img.shape[::-1]]
    print(f"wrote {args.image_out}: {img.shape[1]} x {img.shape[0]} px at {args.dpi:g} dpi "
          f"= {mm[0]:.1f} x {mm[1]:.1f} mm. {det.caption()}")
    return 0


def cmd_calibrate(args) -> int:
    from appliance.errors import ConfigError
    from appliance.geometry.rig import load_rig, save_rig
    from appliance.tools.calibrate import calibrate, collect
    from appliance.tools.calibrate.board import BoardDetector, load_board
    from appliance.tools.calibrate.sources import open_source

    if not args.videos or not args.board:
        raise ConfigError("appliance calibrate: give --videos DIR and --board board.toml "
                          "(or `appliance calibrate board --out board.png` to print one)")
    if args.every < 1:
        raise ConfigError(f"--every must be 1 or more, got {args.every}")
    board = load_board(args.board)
    det = BoardDetector(board)
    given = load_rig(args.intrinsics) if args.intrinsics else None
    src = open_source(args.videos)
    t0 = time.monotonic()
    print(f"{src.directory}: {src.kind}, cameras {', '.join(src.names)}", file=sys.stderr)

    def progress(index, counts):
        if sys.stderr.isatty():
            cells = " ".join(f"{n}:{int(k):>3}" for n, k in zip(src.names, counts))
            print(f"\rframe set {index:>6}  corners {cells}", end="", file=sys.stderr, flush=True)

    obs = collect(src.sets(args.every, args.max_sets), det, src.names, progress)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    t1 = time.monotonic()
    result = calibrate(obs, det, given, args.reference, args.origin_sync, args.refine_intrinsics)
    t2 = time.monotonic()
    text = result.report.text()
    timing = (f"{len(obs.sync)} frame sets with the board; detection {t1 - t0:.1f} s, "
              f"calibration {t2 - t1:.1f} s")
    source = f"from {src.directory} ({timing}); board {args.board}"
    save_rig(result.rig, args.out, comment=f"appliance calibrate {source}\n{text}")
    if args.report:
        Path(args.report).write_text(f"{source}\n{text}\n")
    print(text)
    print(f"wrote {args.out} ({timing})")
    problems = result.report.problems()
    for p in problems:
        print(f"not good enough: {p}", file=sys.stderr)
    return 1 if problems else 0
