"""Commands of the later stages: run, record, eval, bench, and the helpers' modules."""
from __future__ import annotations

import importlib


def cmd_run(args) -> int:
    from .config import load_config
    from .daemon import run

    cfg = load_config(args.config)
    if args.oracle:
        cfg = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"type": "oracle"})})
    return run(cfg, duration_s=args.duration, quiet=args.quiet, publish=not args.no_publish)


# Stage modules that add their own commands with ``register(subparsers)``.
MODULES = ("appliance.eval_detector", "appliance.bench_detect", "appliance.watch", "appliance.calibrate.cli",
           "appliance.doctor", "appliance.eval_reconstruction", "appliance.bench_pipeline",
           "appliance.record_cli")


def register(sub, add, with_config) -> None:
    r = with_config(add("run", cmd_run, "run the appliance (default: the simulated box, the shipped model, "
                                        "Zenoh on loopback)"))
    r.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    r.add_argument("--oracle", action="store_true", help="use the simulator's ground truth as detector")
    r.add_argument("--quiet", action="store_true", help="no stats line once a second")
    r.add_argument("--no-publish", action="store_true", help="do not open a Zenoh session")
    for module in MODULES:
        importlib.import_module(module).register(sub)
