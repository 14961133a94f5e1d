"""``appliance bench chaos``: the chaos soak (appliance/lab/chaos.py)."""
from __future__ import annotations

import json

from appliance import report_file
from appliance.cli.common import subcommand_group
from appliance.lab.chaos import DEFAULT_CONFIG, FAULTS, passed, soak, summary


def cmd_bench_chaos(args) -> int:
    minutes = args.duration / 60 if args.duration else args.minutes
    report_file.prepare(args.json)
    report = soak(minutes, args.config, args.oracle, args.seed, args.faults)
    text = json.dumps(report, indent=2)
    print(text)
    print(summary(report))
    if args.json:
        report_file.write(args.json, text + "\n")
    return 0 if passed(report) else 1


def register(sub) -> None:
    bench = subcommand_group(sub, "bench", "measure parts of the appliance")
    help_ = ("the chaos soak: `appliance run` as systemd runs it, a fault every 10-20 s (views and "
             "the array gone, bad control, a stalled subscriber, SIGSTOP); crashes, recovery, live "
             "poses, RSS, watchdog (exit 1 if the daemon crashed or did not stop cleanly)")
    p = bench.add_parser("chaos", help=help_, description=help_)
    p.add_argument("--minutes", type=float, default=5.0, help="how long (default 5)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="how long in seconds (instead of --minutes)")
    p.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="the daemon's config (its fake array)")
    p.add_argument("--oracle", action="store_true", help="the simulator's truth as detector (less CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--faults", type=lambda s: s.split(","), default=list(FAULTS),
                   help=f"comma-separated fault kinds (default all: {','.join(FAULTS)})")
    p.add_argument("--json", default="", help="also write the report here")
    p.set_defaults(func=cmd_bench_chaos)
