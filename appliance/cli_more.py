"""Commands added by later stages (run, watch, eval, bench, doctor, record, calibrate)."""
from __future__ import annotations


def register(add, with_config) -> None:
    pass
