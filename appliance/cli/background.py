"""`appliance background capture|refresh` and `appliance eval render`: the box from its own views."""
from __future__ import annotations

import json

from appliance import report_file
from appliance.cli.common import daemon_args, subcommand_group, with_config
from appliance.config import load_config


def cmd_background_capture(args) -> int:
    from appliance.tools.background import capture

    cfg = load_config(args.config)
    if args.frames:
        cfg = cfg.model_copy(update={"background": cfg.background.model_copy(update={"frames": args.frames})})
    path, cap, t = capture(cfg, args.out, detect_tools=not args.tools_out,
                           progress=None if args.quiet else (lambda m: print(m, flush=True)))
    print(f"wrote {path}: {len(cap.mesh.faces)} triangles from {len(cap.cameras)} views in {t['total']:.1f} s "
          f"(frame sets {t['frames']:.1f} s, stereo and mesh {t['reconstruct']:.1f} s)")
    return 0


def cmd_background_refresh(args) -> int:
    from pydantic import ValidationError

    from appliance.cli.tools import watch_identity
    from appliance.errors import ApplianceError
    from appliance.publish.control import short_error
    from appliance.publish.schema import BackgroundRequest
    from appliance.tools.background_refresh import refresh
    from appliance.tools.watch import daemon_endpoints

    cfg = load_config(args.config)
    endpoints = args.connect or daemon_endpoints(cfg.zenoh)
    tls, auth = watch_identity(args, cfg, endpoints)
    try:
        req = BackgroundRequest(frames=args.frames or None, spacing_s=args.spacing, tools_out=args.tools_out)
    except ValidationError as exc:      # the daemon would say the same; say it before connecting
        raise ApplianceError(f"bad background request: {short_error(exc)}") from None

    def show(s) -> None:
        if not args.quiet:
            print(f"{s.state}: {s.text}" + (f" ({s.elapsed_s:.0f} s)" if s.elapsed_s else ""), flush=True)

    s = refresh(endpoints, cfg.zenoh.prefix, args.box or cfg.box, req, wait_s=args.wait,
                follow_s=0.0 if args.no_follow else args.follow, tls=tls, auth=auth, progress=show)
    if s.state == "done":
        print(f"drawn: {s.path} ({s.triangles} triangles, in {s.elapsed_s:.1f} s); the previous one is "
              f"{s.path}.prev")
    elif not args.no_follow:
        print(f"still {s.state} after {args.follow:g} s; `appliance watch --status` shows how it ends")
    return 0


def cmd_eval_render(args) -> int:
    from appliance.lab.render_quality import evaluate, figure, format_row

    cfg = load_config(args.config)
    report_file.prepare(args.out)
    if args.figure:
        report_file.prepare(args.figure, "figure", "background.png")
    report, cap, renders = evaluate(cfg, from_source=args.from_source, progress=lambda m: print(m, flush=True))
    print(f"leave one out ({report['images']}):")
    print(format_row(report["leave_one_out"]["mean"]))
    a = report["all_views"]
    print(f"captured from all {len(report['views'])} views in {a['capture_s']:.1f} s, {a['triangles']} triangles, "
          "scored in its own views:")
    for row in a["views"]:
        print(format_row(row))
    print(format_row(a["mean"]))
    if args.figure:
        figure(cfg, cap.mesh, args.figure, held=renders[len(renders) // 2])
        print(f"wrote {args.figure}")
    if args.out:
        report_file.write(args.out, json.dumps(report, indent=1) + "\n")
    return 0


def register(sub) -> None:
    """``background capture`` and ``eval render`` on the top-level subparsers ``sub``."""
    b = sub.add_parser("background", help="the box's background mesh, reconstructed from the cameras",
                       description="the box's background mesh, reconstructed from the cameras")
    bsub = b.add_subparsers(dest="background_command", required=True, metavar="ACTION")
    c = with_config(bsub.add_parser(
        "capture", help="reconstruct the box from a few frame sets (tools masked out) into a GLB mesh",
        description="Take background.frames synced frame sets from the config's source, mask out the "
                    "graspers the detector finds, reconstruct the box by multi-view stereo over the "
                    "calibrated views and write one textured mesh (rig frame, mm). A running daemon "
                    "whose render.background names the file draws it within a second."))
    c.add_argument("--out", help="the .glb to write (default: the file render.background names)")
    c.add_argument("--frames", type=int, default=0, help="frame sets to take (default: background.frames)")
    c.add_argument("--tools-out", action="store_true",
                   help="the tools are out of the box: take the frames as they are, detect nothing")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_background_capture)
    r = daemon_args(bsub.add_parser(
        "refresh", help="capture the background again on the running appliance, without stopping it",
        description="Ask the running daemon (over Zenoh, background/capture) to take frame sets from its "
                    "own loop, mask out the tools it detects and reconstructs, reconstruct the box in a "
                    "low-priority process and draw the new mesh without a restart. The file "
                    "render.background names is replaced; the one before is kept as <file>.prev."))
    r.add_argument("--frames", type=int, default=0, help="frame sets to take (default: background.frames)")
    r.add_argument("--spacing", type=float, default=None, metavar="S",
                   help="seconds between them (default: background.spacing_s)")
    r.add_argument("--tools-out", action="store_true",
                   help="the tools are out of the box: take the frames as they are, mask nothing")
    r.add_argument("--follow", type=float, default=600.0, metavar="S",
                   help="follow the capture this long (default 600 s)")
    r.add_argument("--no-follow", action="store_true", help="return once the daemon has started it")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.set_defaults(func=cmd_background_refresh)

    ev = subcommand_group(sub, "eval", "evaluate parts of the appliance")
    r = with_config(ev.add_parser(
        "render", help="render quality, leave one view out: PSNR and SSIM against each camera's image",
        description="For each camera: capture the background from the other views, render that camera's "
                    "viewpoint, compare with its image (PSNR, SSIM; and the depth against the truth on "
                    "the simulator)."))
    r.add_argument("--from-source", action="store_true",
                   help="the config's source with the tools masked, not the simulated box without tools")
    r.add_argument("--figure", default="", help="also write a PNG: a novel view over the captured background "
                                                "beside one over the true box")
    r.add_argument("--out", default="", help="also write the numbers as JSON")
    r.set_defaults(func=cmd_eval_render)
