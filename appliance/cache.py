"""Where the appliance keeps what it can make again (rendered clips, graphs rewritten for the CPU):
systemd's CacheDirectory under the unit, else $XDG_CACHE_HOME, else ~/.cache; ``easyvis`` in it."""
from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    base = os.environ.get("CACHE_DIRECTORY") or os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "easyvis"
