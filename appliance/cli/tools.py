"""The technician's commands: doctor, watch, record."""
from __future__ import annotations

import json
import time
from pathlib import Path

from appliance.cli.common import with_config
from appliance.config import DEFAULT_CONFIG, load_config
from appliance.config.security import CREDENTIAL, ZenohAuth, ZenohTls
from appliance.publish.security import is_tls
from appliance.errors import ApplianceError
from appliance.tools.doctor import diagnose, exit_code, format_table, summary
from appliance.tools.record import RESERVE_MB, record
from appliance.tools.watch import daemon_endpoints, parse_control, watch


def cmd_doctor(args) -> int:
    if args.frames < 2:
        raise ApplianceError(f"--frames {args.frames}: need at least 2 frame sets to measure a rate")
    cfg = load_config(args.config)
    t0 = time.monotonic()
    checks = diagnose(cfg, frames=args.frames)
    if args.json:
        print(json.dumps([c.as_dict() for c in checks], indent=2))
    else:
        print(format_table(checks))
        print(summary(checks, time.monotonic() - t0))
    return exit_code(checks)


def register_doctor(sub) -> None:
    help_ = ("check cameras, calibration, model, EGL, Zenoh and disk; a table with a fix per line "
             "(exit 0 all pass, 1 warnings, 2 failures)")
    p = sub.add_parser("doctor", help=help_, description=help_)
    with_config(p)
    p.add_argument("--json", action="store_true", help="print the checks as a JSON list")
    p.add_argument("--frames", type=int, default=30, help="frame sets to read from the cameras (default 30)")
    p.set_defaults(func=cmd_doctor)


def register_watch(sub) -> None:
    """Add ``watch`` to an argparse subparsers object."""
    w = sub.add_parser("watch", help="show what an appliance publishes over Zenoh",
                       description="Subscribe to <prefix>/<box>/** and print rate, latency and size "
                                   "per key once a second. With only --status or --control: do that "
                                   "and exit (add --duration to watch as well).")
    w.add_argument("--config", "-c", help="appliance config TOML (default config/box-5cam.toml): "
                                          "prefix, box and the daemon's endpoint")
    w.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="the daemon's or router's endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; "
                        "default: the config's zenoh.listen, or zenoh.connect for a client daemon)")
    w.add_argument("--box", help="box name (default: the config's box)")
    w.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C)")
    w.add_argument("--save", metavar="DIR", help="write received JPEG frames to DIR/<view>/<seq>.jpg")
    w.add_argument("--control", metavar="'NAME eye=x,y,z [target=x,y,z] [fov=deg]'",
                   help="send one ControlMessage that moves (or adds) viewpoint NAME")
    w.add_argument("--status", action="store_true", help="ask the status queryable and print its answer")
    w.add_argument("--tls-ca", metavar="PEM", help="the site CA that signed the daemon's certificate "
                                                   "(default: the config's zenoh.tls.ca)")
    w.add_argument("--tls-cert", metavar="PEM", help="this display's certificate, for mutual TLS")
    w.add_argument("--tls-key", metavar="PEM", help="this display's private key, for mutual TLS")
    w.add_argument("--user", help="user name to give the daemon or router (zenoh.auth)")
    w.add_argument("--password-file", metavar="FILE", help="a file whose first line is --user's password")
    w.set_defaults(func=cmd_watch)


def cmd_watch(args) -> int:
    cfg = load_config(args.config)
    endpoints = args.connect or daemon_endpoints(cfg.zenoh)
    control = parse_control(args.control) if args.control else None
    only_once = (args.status or control is not None) and args.duration is None
    tls, auth = watch_identity(args, cfg, endpoints)
    watch(endpoints, cfg.zenoh.prefix, args.box or cfg.box,
          duration=0.0 if only_once else args.duration,
          save=Path(args.save) if args.save else None,
          control=control, status=args.status, stream=not only_once, tls=tls, auth=auth)
    return 0


def watch_identity(args, cfg, endpoints: list[str]) -> tuple[ZenohTls, ZenohAuth]:
    """watch's TLS and user/password from its flags; for tls/ endpoints the CA defaults to the config's."""
    def path(value: str | None) -> str:          # a flag's path is the shell's, not the config's
        if not value:
            return ""
        return value if value.startswith(CREDENTIAL) else str(Path(value).resolve())

    cert, key = path(args.tls_cert), path(args.tls_key)
    if bool(cert) != bool(key):
        raise ApplianceError("--tls-cert and --tls-key go together: this display's certificate and "
                             "its private key")
    ca = path(args.tls_ca)
    if not ca and cfg.zenoh.tls.ca and any(is_tls(ep) for ep in endpoints):
        ca = cfg.zenoh.tls.ca if cfg.zenoh.tls.ca.startswith(CREDENTIAL) else str(cfg.resolve(cfg.zenoh.tls.ca))
    tls = ZenohTls(ca=ca, cert=cert, key=key, mtls=bool(cert))
    if bool(args.user) != bool(args.password_file):
        raise ApplianceError("--user and --password-file go together")
    auth = ZenohAuth(user=args.user or "", password_file=path(args.password_file))
    return tls, auth


def cmd_record(args) -> int:
    cfg = load_config(args.config)
    config_path = Path(args.config) if args.config else DEFAULT_CONFIG
    r = record(cfg, config_path, args.out, args.duration, args.frames, args.overwrite,
               reserve_mb=args.reserve_mb)
    per = ", ".join(f"{k} {v}" for k, v in r.frames.items())
    rate = (r.frame_sets - 1) / r.seconds if r.seconds > 0 else 0.0
    print(f"wrote {r.directory}: {r.frame_sets} frame sets over {r.seconds:.2f} s ({rate:.1f} /s); "
          f"frames per camera: {per}")
    if r.empty:
        print(f"  {r.empty} frame sets had no view at all and were left out")
    for note in r.notes:
        print(f"  note: {note}")
    print(f"  files: {', '.join(r.files)}")
    print(f"  replay: appliance run --config {r.replay_config}   (or appliance doctor --config ...)")
    return 0


def register_record(sub) -> None:
    help_ = "record the configured cameras to a session folder (videos, timestamps, config, calibration)"
    p = sub.add_parser("record", help=help_, description=help_)
    with_config(p)
    p.add_argument("--out", required=True, help="session folder to create")
    p.add_argument("--duration", type=float, default=None, help="seconds of capture to record")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frame sets")
    p.add_argument("--overwrite", action="store_true", help="replace a session already in --out")
    p.add_argument("--reserve-mb", type=float, default=RESERVE_MB,
                   help=f"MB kept free on the disk: no start without it (and about what the recording "
                        f"takes), a stop when it is reached; 0: no checks (default {RESERVE_MB:g})")
    p.set_defaults(func=cmd_record)
