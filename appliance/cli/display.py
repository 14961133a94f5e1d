"""``appliance display``: the operating-room web page, served from what the daemon publishes."""
from __future__ import annotations

import json
from pathlib import Path

from appliance.cli.common import subcommand_group, with_config
from appliance.config import load_config
from appliance.errors import ApplianceError


def cmd_display(args) -> int:
    from appliance.display.main import run

    if args.port is not None and not 0 <= args.port <= 65535:
        raise ApplianceError(f"--port {args.port}: give a TCP port 1-65535 (0: any free port)")
    cfg = load_config(args.config)
    if args.box:
        cfg = cfg.model_copy(update={"box": args.box})
    return run(cfg, endpoints=args.connect, host=args.host, port=args.port, duration=args.duration)


def register_display(sub) -> None:
    """Add ``display`` to an argparse subparsers object."""
    help_ = ("serve the operating-room display: a web page with every rendered view live, the 3D poses "
             "and the box's health (default http://127.0.0.1:8090/)")
    p = sub.add_parser("display", help=help_, description=help_ + ". Keys: [display] in the config.")
    with_config(p)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="the daemon's or router's Zenoh endpoint (repeatable; default display.connect, "
                        "else the config's zenoh.listen)")
    p.add_argument("--host", help="address to serve the page on (default display.host, 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port of the page (default display.port, 8090; 0: any free)")
    p.add_argument("--box", help="the box the printed address opens (default: the config's box)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.set_defaults(func=cmd_display)
    register_bench_display(sub)


def cmd_bench_display(args) -> int:
    from appliance.display.bench import bench

    if args.duration <= 0 or not 1 <= args.views <= 10:
        raise ApplianceError("--duration must be > 0 and --views 1-10")
    if args.daemon:
        from appliance.config import DEFAULT_CONFIG
        from appliance.display.bench import bench_daemon

        rows = bench_daemon(Path(args.config or DEFAULT_CONFIG), duration=args.duration)
    else:
        rows = bench(tuple(args.transport or ("ws", "mjpeg")), duration=args.duration, views=args.views)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


def register_bench_display(sub) -> None:
    """Add ``bench display`` to the ``bench`` group."""
    help_ = ("the display's transports in headless chromium: glass to glass, frames shown per frame "
             "published, the gateway's and the browser's CPU (a synthetic box publishes)")
    p = subcommand_group(sub, "bench", "benchmarks").add_parser("display", help=help_, description=help_)
    p.add_argument("--transport", action="append", choices=["ws", "mjpeg"],
                   help="WebSocket (the display's) or multipart MJPEG (repeatable; default both)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds measured per transport")
    p.add_argument("--views", type=int, default=5, help="views the synthetic box publishes (640x480, 30 fps)")
    p.add_argument("--daemon", action="store_true",
                   help="instead: the real daemon (appliance run --config) alone, with the display page, alone "
                        "again: its rate and CPU, glass to glass against its capture -> publish")
    with_config(p)
    p.add_argument("--out", help="also write the rows as JSON here")
    p.set_defaults(func=cmd_bench_display)
