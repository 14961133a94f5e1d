"""``appliance dataset``: make training data (synth, relabel, crops, order-jaws), bring labelled
images in and out of it (import, export), and mine a recording for the frames to label (mine)."""
from __future__ import annotations

from pathlib import Path

from appliance.cli.common import with_config
from appliance.errors import ApplianceError


def cmd_dataset_synth(args) -> int:
    from appliance.lab.dataset import synth

    from appliance.lab.dataset import AUGMENTS

    counts = synth(Path(args.out), args.images, seed=args.seed, val_images=args.val_images,
                   augment_p=AUGMENTS[args.augment])
    print(f"wrote {args.out}: {counts}")
    return 0


def cmd_dataset_relabel(args) -> int:
    from appliance.lab.dataset import relabel

    print(f"wrote {args.out}: {relabel(Path(args.src), Path(args.out))}")
    return 0


def cmd_dataset_crops(args) -> int:
    from appliance.lab.dataset import head_crops

    size = tuple(args.size) if args.size else (320, 256)
    print(f"wrote {args.data}: {head_crops(Path(args.data), size=size, max_images=args.images, seed=args.seed)}")
    return 0


def cmd_dataset_order_jaws(args) -> int:
    from appliance.lab.dataset import order_labels

    print(f"ordered the jaws in {args.data}: {order_labels(Path(args.data))}")
    return 0


def cmd_dataset_import(args) -> int:
    from appliance.lab.exchange import import_dataset

    if args.copies < 0:
        raise ApplianceError(f"--copies {args.copies}: give 0 or more substituted copies per image")
    r = import_dataset(args.format, Path(args.src), Path(args.out), args.split,
                       images=Path(args.images) if args.images else None, copies=args.copies,
                       seed=args.seed, overwrite=args.overwrite)
    print(f"imported {r['images']} images into {args.out} split {r['split']}: {r['grasper']} graspers, "
          f"{r['bean']} beans; {r['masked']} with object masks, {r['marker']} with marker masks")
    if "variants" in r:
        v = r["variants"]
        print(f"  S2-S4 made from S1: {v['substituted']} substituted, {v['unmasked']} without masks copied as they are")
    if "substituted" in r:
        s = r["substituted"]
        print(f"  {s['copies']} substituted copies ({s['marker']} marker, {s['background']} background); "
              f"{s['unmasked']} images without masks have none")
    return 0


def cmd_dataset_export(args) -> int:
    from appliance.lab.exchange import export_dataset

    r = export_dataset(Path(args.data), args.split, args.format, Path(args.out))
    print(f"wrote {r['written']}: {r['images']} images, {r['objects']} objects, {r['masked']} images with masks")
    return 0


def cmd_dataset_mine(args) -> int:
    import json

    from appliance.config import load_config
    from appliance.lab import mine as mining
    from appliance.lab import prelabel

    rec = Path(args.recording)
    config = Path(args.config) if args.config else rec / "replay.toml"
    if not config.exists():
        raise ApplianceError(f"{rec}: no replay.toml (the config `appliance record` writes there); "
                             "give the config it was recorded with: --config FILE")
    settings = mining.MineSettings(reproj_px=args.reproj_px, missing_views=args.missing_views,
                                   jump_px=args.jump_px, min_score=args.min_score,
                                   keep=args.keep, min_gap=args.min_gap)
    miner = mining.mine(load_config(config), rec, settings, frames=args.frames,
                        progress=lambda m: print(m, flush=True))
    chosen = miner.pick()
    frames = prelabel.read_images(miner, rec, {(m.index, v) for m in chosen for v in m.views()})
    out = Path(args.out)
    written = prelabel.write(out, rec, miner, chosen, frames)
    counts = miner.counts()
    report = {"recording": str(rec.resolve()), "config": str(config.resolve()),
              "settings": settings.__dict__, **counts,
              "kept": [{"index": m.index, "sync_index": m.sync_index, "score": round(m.score, 3),
                        "flags": [f.as_dict() for f in m.flags]} for m in chosen],
              "all": [{"index": m.index, "sync_index": m.sync_index, "flags": [f.as_dict() for f in m.flags]}
                      for m in miner.sets if m.flags],
              "written": written}
    (out / "mine.json").write_text(json.dumps(report, indent=1))
    kinds = ", ".join(f"{k} {sum(v.values())}" for k, v in counts["flags"].items())
    print(f"mined {rec}: {counts['frame_sets']} frame sets, {counts['flagged']} flagged ({kinds})")
    print(f"wrote {out}: the worst {len(chosen)} frame sets, {written['images']} flagged views with "
          f"{written['labels']} pre-labels ({written['agreed_3']} placed by 3 or more views): images/, "
          f"annotations.json (COCO), annotations.xml (CVAT), mine.json")
    print(f"  after correcting them: appliance dataset import --format coco --src {out / 'annotations.json'} "
          f"--out DATASET")
    return 0


def register(sub) -> None:
    """Add ``dataset`` and its actions to the top-level subparsers."""
    help_ = "make, import, export and mine training data"
    d = sub.add_parser("dataset", help=help_, description=help_)
    d.set_defaults(func=None)
    dsub = d.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    ds = dsub.add_parser("synth", help="render an ST-Pose-style dataset (Ultralytics pose format)")
    ds.add_argument("--out", required=True)
    ds.add_argument("--images", type=int, default=3000)
    ds.add_argument("--val-images", type=int, default=300)
    ds.add_argument("--seed", type=int, default=0)
    ds.add_argument("--augment", choices=["none", "marker", "background", "both"], default="both",
                    help="substitution on the training images: the paper's M1 (none) to M4 (both, the default); "
                         "the scenes are the same for every choice, and S1-S4 too")
    ds.set_defaults(func=cmd_dataset_synth)
    dr = dsub.add_parser("relabel", help="rewrite grasper boxes as head boxes (datasets made before they were)")
    dr.add_argument("--src", required=True)
    dr.add_argument("--out", required=True)
    dr.set_defaults(func=cmd_dataset_relabel)
    dc = dsub.add_parser("crops", help="add native-resolution windows around grasper heads (for the refine pass)")
    dc.add_argument("--data", required=True, help="dataset folder (its train split gets the crops)")
    dc.add_argument("--images", type=int, default=None, help="at most this many crops")
    dc.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="window size (default 320 256)")
    dc.add_argument("--seed", type=int, default=0)
    dc.set_defaults(func=cmd_dataset_crops)
    do = dsub.add_parser("order-jaws", help="label jaw A as the tip left of the shaft axis (datasets made before)")
    do.add_argument("--data", required=True)
    do.set_defaults(func=cmd_dataset_order_jaws)

    di = dsub.add_parser("import", help="labelled images (COCO keypoints, CVAT for images, Ultralytics pose) "
                                        "into a dataset, checked, with the S1-S4 substitutions")
    di.add_argument("--format", required=True, choices=["coco", "cvat", "yolo"],
                    help="coco: a COCO keypoints JSON; cvat: a CVAT for images 1.1 XML; yolo: an Ultralytics "
                         "pose folder (data.yaml, images/, labels/)")
    di.add_argument("--src", required=True, help="the JSON or XML file (or a folder holding annotations.json / "
                                                 "annotations.xml), or the Ultralytics folder")
    di.add_argument("--images", default=None, help="the folder the file's image names are relative to "
                                                   "(default: images/ beside the file, else its folder)")
    di.add_argument("--out", required=True, help="dataset folder (made, or added to)")
    di.add_argument("--split", default="train", help="train (default), val (written as S1, with S2-S4 made "
                                                     "from it) or any other split name")
    di.add_argument("--copies", type=int, default=1, help="substituted copies of each training image with "
                                                          "masks (default 1; 0 for none)")
    di.add_argument("--seed", type=int, default=0)
    di.add_argument("--overwrite", action="store_true", help="replace images already in the split")
    di.set_defaults(func=cmd_dataset_import)

    de = dsub.add_parser("export", help="a dataset split as COCO keypoints, CVAT for images or Ultralytics pose")
    de.add_argument("--data", required=True, help="dataset folder")
    de.add_argument("--split", default="train")
    de.add_argument("--format", required=True, choices=["coco", "cvat", "yolo"])
    de.add_argument("--out", required=True, help="folder to write (annotations.json or .xml and images/)")
    de.set_defaults(func=cmd_dataset_export)

    dm = with_config(dsub.add_parser(
        "mine", help="run detection and reconstruction over a recording, flag the frame sets the model gets "
                     "wrong, keep the worst and pre-label them from the other views"))
    dm.add_argument("--recording", required=True, help="a session folder written by `appliance record` "
                                                       "(its replay.toml is the default --config)")
    dm.add_argument("--out", required=True, help="folder for the flagged images, their pre-labels and mine.json")
    dm.add_argument("--keep", type=int, default=20, help="the worst this many frame sets (default 20)")
    dm.add_argument("--min-gap", type=int, default=0,
                    help="frame sets between two kept ones (default: the session's length / (2 keep))")
    dm.add_argument("--reproj-px", type=float, default=0.0,
                    help="a view disagrees beyond this reprojection error (default reconstruct.reject_threshold_px)")
    dm.add_argument("--missing-views", type=int, default=3,
                    help="a view misses a tool that at least this many others see (default 3)")
    dm.add_argument("--jump-px", type=float, default=16.0,
                    help="a keypoint's second difference over three frame sets in one view, px (default 16)")
    dm.add_argument("--min-score", type=float, default=0.1,
                    help="detections from this score up to detector.conf_threshold are unsure ones (default 0.1)")
    dm.add_argument("--frames", type=int, default=None, help="only the first this many frame sets")
    dm.set_defaults(func=cmd_dataset_mine)
