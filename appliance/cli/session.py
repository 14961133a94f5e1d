"""``appliance session start|stop|summary|list`` and ``appliance eval scoring``."""
from __future__ import annotations

import datetime
import json
from pathlib import Path

from appliance.cli.common import daemon_args, subcommand_group, with_config
from appliance.config import load_config
from appliance.errors import ApplianceError


def register(sub) -> None:
    """Add ``session`` and ``eval scoring`` to an argparse subparsers object."""
    s = sub.add_parser("session", help="start and stop a trainee's scored session; read its summary",
                       description="A session scores one trainee at one task from the 3D poses: bean-drop "
                                   "events and motion metrics (docs/scoring.md). start/stop talk to the "
                                   "running appliance over Zenoh; summary/list read the state directory.")
    ssub = s.add_subparsers(dest="session_command", required=True, metavar="ACTION")
    st = daemon_args(ssub.add_parser("start", help="start a session on the running appliance"))
    st.add_argument("--trainee", required=True, help="who is training (written in the summary)")
    st.add_argument("--task", default="bean-drop", help="the task (default bean-drop)")
    st.set_defaults(func=cmd_start)
    sp = daemon_args(ssub.add_parser("stop", help="stop the running session and print its summary"))
    sp.set_defaults(func=cmd_stop)
    sm = with_config(ssub.add_parser("summary", help="print a session's summary (default: the last one)"))
    sm.add_argument("path", nargs="?", help="a session folder or its summary.json (default: the newest "
                                            "under the state directory)")
    sm.add_argument("--json", action="store_true", help="the summary.json as it is")
    sm.set_defaults(func=cmd_summary)
    ls = with_config(ssub.add_parser("list", help="list the sessions in the state directory"))
    ls.set_defaults(func=cmd_list)

    ev = subcommand_group(sub, "eval", "evaluate against the simulator's truth")
    e = with_config(ev.add_parser("scoring", help="score simulated sessions through the real pipeline "
                                                  "against the simulator's truth (events, path length)"))
    e.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    e.add_argument("--seconds", type=float, default=30.0, help="session length (the clip rendered for it)")
    e.add_argument("--fps", type=float, default=15.0)
    e.add_argument("--graspers", type=int, choices=(1, 2), default=None, help="default: the config's sim.graspers")
    e.add_argument("--oracle", action="store_true", help="the simulator's ground truth as detector")
    e.add_argument("--out", default="runs/scoring", help="summaries go to OUT/sessions/<id>/")
    e.set_defaults(func=cmd_eval_scoring)


def _send(args, msg):
    from appliance.cli.tools import watch_identity
    from appliance.tools import session
    from appliance.tools.watch import daemon_endpoints

    cfg = load_config(args.config)
    endpoints = args.connect or daemon_endpoints(cfg.zenoh)
    tls, auth = watch_identity(args, cfg, endpoints)
    return session.send(endpoints, cfg.zenoh.prefix, args.box or cfg.box, msg, args.wait, tls, auth)


def cmd_start(args) -> int:
    from appliance.publish.schema import SessionControl
    from appliance.score.session import session_id

    sid = session_id(args.trainee, args.task, datetime.datetime.now(datetime.timezone.utc))
    answer = _send(args, SessionControl(action="start", trainee=args.trainee, task=args.task, session_id=sid))
    print(f"session {answer.session_id} running on box {answer.box}: trainee {answer.trainee}, task {answer.task}")
    return 0


def cmd_stop(args) -> int:
    from appliance.publish.schema import SessionControl
    from appliance.score.report import format_summary

    print(format_summary(_send(args, SessionControl(action="stop"))))
    return 0


def _state(args) -> Path:
    from appliance.score.report import state_dir

    return state_dir(load_config(args.config).score)


def cmd_summary(args) -> int:
    from appliance.score.report import SUMMARY, format_summary, read_summary, sessions

    if args.path:
        path = Path(args.path)
    else:
        found = sessions(_state(args))
        if not found:
            raise ApplianceError(f"no session summaries under {_state(args) / 'sessions'}; give a "
                                 "session folder, or set score.state_dir")
        path = found[-1]
    file = path / SUMMARY if path.is_dir() else path
    if not file.exists():
        raise ApplianceError(f"{file}: no such summary (a session folder holds {SUMMARY})")
    try:
        msg = read_summary(file)
    except ValueError as exc:
        raise ApplianceError(f"{file}: not a session summary ({str(exc).splitlines()[0]})") from None
    print(json.dumps(msg.model_dump(), indent=2) if args.json else format_summary(msg))
    return 0


def cmd_list(args) -> int:
    from appliance.score.report import read_summary, sessions

    for folder in sessions(_state(args)):
        m = read_summary(folder)
        print(f"{m.session_id}  {m.trainee or '-':<16} {m.task:<12} {m.elapsed_s:7.1f} s  "
              f"placed {m.beans_placed:2d}  drops {m.drops:2d}")
    return 0


def cmd_eval_scoring(args) -> int:
    from appliance.lab import eval_scoring

    cfg = load_config(args.config)
    if args.oracle:
        cfg = cfg.model_copy(update={"detector": cfg.detector.model_copy(update={"type": "oracle"})})
    if args.graspers:
        cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"graspers": args.graspers})})
    results = []
    for seed in args.seeds:
        results.append(eval_scoring.evaluate(cfg, seed, args.seconds, args.fps, Path(args.out)))
        print(eval_scoring.report(results[-1:]).split("\n", 1)[1] if len(results) > 1
              else eval_scoring.report(results[-1:]), flush=True)
    worst = max((abs(e) for r in results for e in r.path_error().values()), default=0.0)
    print(f"{len(results)} sessions ({'oracle' if args.oracle else cfg.detector.type}, {args.fps:g} fps, "
          f"{args.seconds:g} s): missed {sum(len(r.missed) for r in results)}, phantoms "
          f"{sum(len(r.phantoms) for r in results)}, max |dt| {max(r.max_dt() for r in results):.3f} s, "
          f"worst path error {100 * worst:.2f} %; summaries under {Path(args.out) / 'sessions'}")
    return 0
