"""The machine a measurement ran on: every benchmark figure names it (machines of one kind differ)."""
from __future__ import annotations

import os
from pathlib import Path


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name as /proc/cpuinfo gives it ("unknown CPU" where there is none)."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def machine() -> str:
    """``<CPU model>, <n> cores`` (the cores this process may use)."""
    return f"{cpu_model()}, {len(os.sched_getaffinity(0))} cores"
