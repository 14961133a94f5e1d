"""The chaos soak, as a script: the same as `appliance bench chaos` (appliance/lab/chaos.py).

    .venv/bin/python bench/chaos_soak.py --minutes 5 [-c config/box-5cam.toml] [--oracle] [--json out.json]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from appliance.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", "chaos", *sys.argv[1:]]))
