"""glibc's allocator, told what the appliance knows about its memory (not glibc: nothing happens)."""
from __future__ import annotations

import ctypes


def _libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def limit_malloc_arenas(n: int = 2) -> None:
    """At most ``n`` glibc malloc arenas, set before the pipeline's threads start. By default
    each thread that allocates gets its own arena, and frames decoded in the decode pool are
    freed by the detect thread: the 10-view soak's resident size kept creeping (+2.0 MB over
    its second 5 minutes; with 2 arenas +0.34 MB, at the same rate)."""
    try:
        _libc().mallopt(-8, int(n))   # M_ARENA_MAX
    except AttributeError:           # no glibc
        pass


def release_freed() -> None:
    """Give what was freed back to the system (glibc keeps it for the next allocation): after a
    one-off peak such as a detector's load (detect/graph.py's check: a fresh process with one
    detector 114 -> 93 MB, the export's graph alone 91)."""
    try:
        _libc().malloc_trim(0)
    except AttributeError:
        pass
