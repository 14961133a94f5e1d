"""``appliance eval detector``: the scores of ``evaluate.py`` for a model and a dataset, as a
table shaped like the paper's Table II and as JSON."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from appliance import report_file
from appliance.errors import ApplianceError
from appliance.cli.common import subcommand_group, with_model_and_data
from appliance.lab.evaluate import VARIANTS, evaluate, table


def cmd_eval_detector(args) -> int:
    from appliance.config import load_config
    from appliance.detect.model import Detector

    cfg = load_config(getattr(args, "config", None))
    report_file.prepare(args.out)
    model = Path(args.model) if args.model else cfg.resolve(cfg.detector.model)
    refine = cfg.detector.refine if args.refine is None else args.refine
    head = cfg.detector.head_model if args.head_model is None else args.head_model
    det = Detector(model, providers=cfg.detector.providers, conf_threshold=args.min_conf,
                   iou_threshold=cfg.detector.iou_threshold, threads=cfg.detector.threads,
                   input_hw=tuple(args.input) if args.input else None,
                   refine=refine, refine_min_score=cfg.detector.conf_threshold,
                   head_model=cfg.resolve(head) if head else None,
                   head_kpt_conf=cfg.detector.kpt_conf_threshold)
    sigmas = args.oks_sigmas or cfg.detector.oks_sigmas
    if isinstance(sigmas, dict):  # per class name -> (nc, K)
        sigmas = [sigmas[det.names[c]] for c in sorted(det.names)]
    sigmas = np.asarray(sigmas, float)
    result = evaluate(det, Path(args.data), args.variants, sigmas=sigmas,
                      conf_threshold=cfg.detector.conf_threshold, limit=args.limit,
                      symmetric_jaws=not args.ordered_jaws)
    result["provider"] = det.provider
    result["input_hw"] = list(det.input_hw)
    result["refine"] = det.refine
    result["head_model"] = str(det.head.path) if det.head else None
    import hashlib

    result["model_sha256"] = hashlib.sha256(model.read_bytes()).hexdigest()
    text = table(result, det.names)
    print(text)
    report_file.write(args.out, json.dumps(_plain(result), indent=1, allow_nan=False) + "\n")
    return 0


def _plain(o):
    """JSON-ready: numpy scalars to Python, NaN (no ground truth) to null."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, (np.integer, np.floating)):
        o = o.item()
    return None if isinstance(o, float) and not np.isfinite(o) else o


def cmd_paper_tables(args) -> int:
    from appliance.cli.common import training_venv
    from appliance.lab import paper_tables as pt

    training_venv("ultralytics")
    if args.fractions and not all(0 < f <= 1 for f in args.fractions):
        raise ApplianceError(f"--fractions {args.fractions}: each a share of the data in (0, 1]")
    plan = pt.Plan(out=Path(args.out), minutes=args.minutes, images=args.images, seed=args.seed,
                   init=args.init, scale=args.scale, models=tuple(args.models),
                   fractions=tuple(args.fractions))
    results = pt.run(plan)
    text = pt.markdown(results)
    (plan.out / "tables.md").write_text(text)
    png = pt.plot(results, plan.out / "pruning.png")
    print(text)
    print(f"wrote {plan.out / 'tables.md'}, {png} and {plan.out / 'tables.json'}")
    return 0


def register(sub) -> None:
    """Add ``eval detector`` to the top-level subparsers ``sub``."""
    ev = subcommand_group(sub, "eval", "evaluate parts of the appliance")
    p = ev.add_parser("detector", help="box and pose P, R, mAP on the validation variants S1-S4 (Table II)")
    with_model_and_data(p)
    p.add_argument("--out", default="eval.json")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--limit", type=int, default=None, help="at most this many images per variant")
    p.add_argument("--input", type=int, nargs=2, metavar=("H", "W"),
                   help="the pose model's input size (default: the size it was exported at); the shipped "
                        "configs' whole frames run at detector.input")
    p.add_argument("--min-conf", type=float, default=0.001, help="detector threshold for the mAP sweep")
    p.add_argument("--oks-sigmas", type=float, nargs="+",
                   help="override detector.oks_sigmas with K values for every class; "
                        "0.364 x4 reproduces Ultralytics' val OKS for 4 keypoints (sigma 1/K, area 0.53 WH)")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="the second pass on native-resolution windows (default: detector.refine)")
    p.add_argument("--head-model", default=None,
                   help="the grasper head model ONNX, or \"\" for none (default: detector.head_model)")
    p.add_argument("--ordered-jaws", action="store_true",
                   help="score jaw tips in the model's slot order (as Ultralytics val does)")
    p.set_defaults(func=cmd_eval_detector)

    from appliance.lab.paper_tables import MODELS, Plan

    t = ev.add_parser("paper-tables", help="train M1-M4 and the pruned M4s, time-boxed, and write the paper's "
                                           "Table II and pruning tables beside ours, with a plot (the [train] extra)")
    t.add_argument("--out", default="runs/paper-tables", help="folder for the datasets, runs, tables.md, "
                                                                "tables.json and pruning.png; a rerun resumes")
    t.add_argument("--minutes", type=float, default=Plan.minutes, help="training budget of each model")
    t.add_argument("--images", type=int, default=Plan.images, help="synthetic training images of each dataset")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--init", default=Plan.init, help="start of every model: pretrained (COCO), a .pt, or \"\" "
                                                     "for none")
    t.add_argument("--scale", choices=["t", "n"], default=Plan.scale)
    t.add_argument("--models", nargs="+", choices=list(MODELS), default=list(MODELS))
    t.add_argument("--fractions", type=float, nargs="*", default=list(Plan.fractions),
                   help="shares of the M4 data for the pruning table (1.0 is M4 itself)")
    t.set_defaults(func=cmd_paper_tables)
