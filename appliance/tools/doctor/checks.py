"""The report's building blocks: the statuses, the thresholds every check compares against, one
report line (`Check`) and what reading the cameras gave (`Capture`); it checks nothing itself.
"""
from __future__ import annotations

from dataclasses import dataclass, field

PASS, WARN, FAIL, SKIP = "pass", "warn", "fail", "skip"
EXIT_CODES = {PASS: 0, SKIP: 0, WARN: 1, FAIL: 2}

BLACK, SATURATED = 15.0, 240.0          # mean grey level 0-255
RATE_WARN, RATE_FAIL = 0.9, 0.5         # measured / nominal frame rate
BPE_WARN_PX, BPE_FAIL_PX = 3.0, 8.0
DISK_WARN_BYTES, DISK_FAIL_BYTES = 5e9, 1e9
DISPLAY_WAIT_S = 1.0                    # for a display's liveliness token to arrive
BPE_SETS = 5                            # frame sets the detector and reconstruction run on
SPEED_RUNS = 3
RUN_SETS = 16                           # consecutive frame sets kept to time the detect stage as the daemon runs it


@dataclass
class Check:
    """One line of the report."""

    name: str
    status: str
    detail: str
    fix: str = ""
    data: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        # driver errors list one camera a line; a report line stays one line
        self.detail = "; ".join(p.strip() for p in self.detail.splitlines() if p.strip())

    def as_dict(self) -> dict:
        return {"check": self.name, "status": self.status, "detail": self.detail, "fix": self.fix,
                "data": self.data}


@dataclass
class Capture:
    """What reading the source gave. stamps: per frame set, capture_ns per view (None = missing)."""

    cameras: list                   # drivers.source.CameraInfo
    stamps: list[list[int | None]] = field(default_factory=list)
    skews: list[tuple[int, ...]] = field(default_factory=list)
    samples: list = field(default_factory=list)    # a few whole FrameSets, images included
    run: list = field(default_factory=list)        # the first RUN_SETS FrameSets, in order
    timing: list = field(default_factory=list)     # every FrameSet read, its frames without images
    counts: dict = field(default_factory=dict)     # the source's sync counters (V4L2Source.sync_counts)
    empty: int = 0                  # reads that gave no frame at all
    waited_s: float = 0.0
    error: str = ""
