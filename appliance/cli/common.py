"""Argument helpers the command modules share."""
from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from pathlib import Path

from appliance.errors import ApplianceError


def training_venv(module: str) -> None:
    """Re-run this command in .venv-train (the [train] extra) if ``module`` is not here."""
    if importlib.util.find_spec(module) is None:
        train_bin = Path(__file__).resolve().parents[2] / ".venv-train" / "bin" / "appliance"
        if train_bin.exists() and Path(sys.executable).resolve() != train_bin.parent / "python":
            os.execv(str(train_bin), [str(train_bin), *sys.argv[1:]])
        raise ApplianceError(f"`appliance {sys.argv[1] if len(sys.argv) > 1 else 'train'}` needs the training "
                             "extra: make train-env (or pip install '.[train]')")


def subcommand_group(sub, name: str, help_: str):
    """The sub-subparsers of top-level command ``name`` (``eval``, ``bench``), made once;
    stage modules add their actions to it."""
    parser = sub.choices.get(name) or sub.add_parser(name, help=help_, description=help_)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return parser.add_subparsers(dest=f"{name}_command", required=True, metavar="ACTION")


def with_config(p):
    """``--config``/``-c`` on parser ``p`` (returned)."""
    p.add_argument("--config", "-c", help="appliance config TOML (default config/box-5cam.toml)")
    return p


def daemon_args(p):
    """``--config``, where the running daemon is and this operator's identity, on ``p`` (returned):
    the arguments of the commands that talk to ``appliance run`` over Zenoh."""
    with_config(p)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="the daemon's or router's endpoint (default: the config's zenoh.listen)")
    p.add_argument("--box", help="box name (default: the config's box)")
    p.add_argument("--wait", type=float, default=5.0, metavar="S", help="how long to wait for the answer")
    p.add_argument("--tls-ca", metavar="PEM", help="the site CA (default: the config's zenoh.tls.ca)")
    p.add_argument("--tls-cert", metavar="PEM", help="this operator's certificate, for mutual TLS")
    p.add_argument("--tls-key", metavar="PEM", help="this operator's private key, for mutual TLS")
    p.add_argument("--user", help="user name to give the daemon or router (zenoh.auth)")
    p.add_argument("--password-file", metavar="FILE", help="a file whose first line is --user's password")
    return p


def with_model_and_data(p):
    """``--config``, ``--data`` (an ``appliance dataset synth`` folder) and ``--model`` on ``p``
    (returned): the detector commands' common arguments."""
    with_config(p)
    p.add_argument("--data", default="runs/dataset")
    p.add_argument("--model", default="", help="ONNX model (default: detector.model from the config)")
    return p
