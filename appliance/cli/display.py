"""``appliance display``: the operating-room web page, served from what the daemon publishes."""
from __future__ import annotations

from appliance.cli.common import with_config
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
