"""``appliance router``: the operating room's Zenoh router (config/or-router.json5)."""
from __future__ import annotations

from appliance.config import REPO
from appliance.tools.router import run


def cmd_router(args) -> int:
    return run(args.config, args.listen, args.insecure, args.duration)


def register(sub) -> None:
    help_ = ("run the operating room's Zenoh router (boxes and displays as its clients, mutual TLS, "
             "access control) from a JSON5 Zenoh config")
    p = sub.add_parser("router", help=help_, description=help_)
    p.add_argument("--config", "-c", default=str(REPO / "config" / "or-router.json5"),
                   help="the router's Zenoh config (default config/or-router.json5; relative paths in "
                        "it are from its folder)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="listen here instead of the file's listen.endpoints (repeatable)")
    p.add_argument("--insecure", action="store_true",
                   help="allow a plain listener beyond loopback or no access control (a closed lab network)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=cmd_router)
