"""The lab's measuring commands: eval reconstruction, bench detector, bench pipeline."""
from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

from appliance import report_file
from appliance.cli.common import subcommand_group, with_model_and_data
from appliance.config import REPO, load_config
from appliance.lab.bench_detector import bench, bench_guided, report, report_guided
from appliance.lab.bench_pipeline import bench_naive_one, bench_one, format_naive, format_result
from appliance.lab.eval_reconstruction import evaluate, format_table


def cmd_eval_reconstruction(args) -> int:
    report_file.prepare(args.out)
    res = evaluate(args.config, args.frames, args.detector, args.noise_px, args.perturb_deg,
                   args.perturb_mm, args.threshold_px, args.seed)
    print(format_table(res))
    if args.out:
        report_file.write(args.out, json.dumps(res, indent=2) + "\n")
    return 0


def register_eval_reconstruction(sub) -> None:
    ev = subcommand_group(sub, "eval", "evaluate parts of the appliance")
    p = ev.add_parser("reconstruction", help="BPE per number of views (Table I) and 3D error vs ground truth")
    p.add_argument("--config", "-c")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--detector", choices=["model", "oracle"], default="model")
    p.add_argument("--noise-px", type=float, default=1.0, help="oracle keypoint noise")
    p.add_argument("--perturb-deg", type=float, default=0.0)
    p.add_argument("--perturb-mm", type=float, default=0.0)
    p.add_argument("--threshold-px", type=float, default=None,
                   help="view rejection threshold (default: the config's reconstruct.reject_threshold_px)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    p.set_defaults(func=cmd_eval_reconstruction)


def cmd_bench_detector(args) -> int:
    cfg = load_config(getattr(args, "config", None))
    report_file.prepare(args.out)
    model = Path(args.model) if args.model else cfg.resolve(cfg.detector.model)
    r = bench(model, Path(args.data), sets=args.sets, views=args.views, threads=args.threads or cfg.detector.threads,
              conf=cfg.detector.conf_threshold, iou=cfg.detector.iou_threshold, stock=not args.no_stock,
              ablation=args.ablation, window_hw=tuple(cfg.detector.window) or None,
              full_every=cfg.detector.full_every, refine=cfg.detector.refine,
              head_model=cfg.resolve(cfg.detector.head_model) if cfg.detector.head_model else None,
              input_hw=tuple(cfg.detector.input) or None)
    print(report(r))
    if args.clip:
        r["clip"] = bench_guided(cfg, sets=args.sets, stock=not args.no_stock)
        print(report_guided(r["clip"]))
    if args.out:
        report_file.write(args.out, json.dumps(r, indent=1) + "\n")
    return 0


def register_bench_detector(sub) -> None:
    """Add ``bench detector`` to the top-level subparsers ``sub``."""
    bn = subcommand_group(sub, "bench", "measure the speed of parts of the appliance")
    p = bn.add_parser("detector", help="5-view frame sets -> detections: median and p99, ours vs Ultralytics")
    with_model_and_data(p)
    p.add_argument("--sets", type=int, default=300)
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--threads", type=int, default=0, help="intra-op threads (default: detector.threads)")
    p.add_argument("--no-stock", action="store_true", help="leave out Ultralytics' predictor")
    p.add_argument("--ablation", action="store_true", help="also a square input and one call per view")
    p.add_argument("--clip", action="store_true",
                   help="also the config's tracker-guided detect stage on the fake array's clip, against the "
                        "stock predictor on the same frame sets")
    p.add_argument("--out", default="", help="also write the numbers as JSON")
    p.set_defaults(func=cmd_bench_detector)


def cmd_bench_pipeline(args) -> int:
    configs = args.config or [str(REPO / "config" / "box-5cam.toml"), str(REPO / "config" / "box-10cam.toml")]
    report_file.prepare(args.out)
    results = []
    # each config in a fresh process: a second pipeline in the same one would count what the
    # first left behind in its resident size (10 views after 5 read 429 MB, alone 345-353)
    ctx = multiprocessing.get_context("spawn")
    for c in configs:
        with ctx.Pool(1) as pool:
            r = pool.apply(bench_one, (Path(c), args.duration, args.detector, args.fps))
        if args.naive:
            with ctx.Pool(1) as pool:
                r["naive"] = pool.apply(bench_naive_one, (Path(c), args.duration, args.detector, args.fps))
        print(format_result(r) + ("\n" + format_naive(r["naive"], r) if args.naive else ""), flush=True)
        results.append(r)
    if args.out:
        report_file.write(args.out, json.dumps(results, indent=2) + "\n")
    return 0


def register_bench_pipeline(sub) -> None:
    b = subcommand_group(sub, "bench", "measure the speed of parts of the appliance")
    p = b.add_parser("pipeline", help="stage timings of the whole loop, 5 and 10 views (fake arrays)")
    p.add_argument("--config", "-c", action="append", help="config(s) to run (default: 5- and 10-camera)")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--detector", choices=["model", "oracle"], default="model")
    p.add_argument("--fps", type=float, default=None, help="override the fake arrays' frame rate")
    p.add_argument("--naive", action="store_true",
                   help="also run the straightforward one-thread pipeline on each config and print the ratio")
    p.add_argument("--out", default="")
    p.set_defaults(func=cmd_bench_pipeline)
