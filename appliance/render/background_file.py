"""The background mesh file, watched: a new version is picked up without a restart.

The render thread calls ``poll()`` between frames. Once a second it looks at the file's
modification time and size; when they have changed and then held for one more look (a file
copied in slowly is not read half-written; ``appliance background capture`` renames a finished
file into place), a thread of its own loads it, so rendering goes on meanwhile, and the next
``poll()`` hands the mesh over for the render thread to upload. A file that does not load is
reported once per version and the old background stays. A capture the daemon made itself
(``pipeline/background_refresh.py``) is handed over with ``offer()``, already loaded.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

import trimesh

from appliance.render.novel import load_background

log = logging.getLogger("appliance.render.background")


class BackgroundFile:
    """Watches ``render.background`` (``spec``: "sim", or a path ``resolve`` maps)."""

    def __init__(self, spec: str, resolve, poll_s: float = 1.0):
        self.spec, self.resolve, self.poll_s = spec, resolve, poll_s
        self.path = None if spec == "sim" else Path(resolve(spec))
        self._stamp = self._now()         # the version loaded (or failed) last
        self._pending = None              # a changed stamp seen once, waiting to hold
        self._next = time.monotonic() + poll_s
        self._ready: trimesh.Trimesh | None = None
        self._taken: threading.Event | None = None      # set when an offered mesh is handed over
        self._loading: threading.Thread | None = None
        self._lock = threading.Lock()
        self.reloads = 0
        self.errors: list[str] = []

    def _now(self):
        if self.path is None:
            return None
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size)

    def poll(self) -> trimesh.Trimesh | None:
        """A newly loaded mesh, once; None while nothing changed (cheap: call it every frame)."""
        with self._lock:
            if self._ready is not None:
                mesh, self._ready = self._ready, None
                if self._taken is not None:
                    self._taken.set()
                    self._taken = None
                return mesh
        now = time.monotonic()
        if self.path is None or now < self._next or (self._loading and self._loading.is_alive()):
            return None
        self._next = now + self.poll_s
        stamp = self._now()
        if stamp is None or stamp == self._stamp:
            self._pending = None
            return None
        if stamp != self._pending:          # changed: look once more before reading it
            self._pending = stamp
            return None
        self._stamp, self._pending = stamp, None
        self._loading = threading.Thread(target=self._load, name="background-load", daemon=True)
        self._loading.start()
        return None

    def offer(self, mesh: trimesh.Trimesh) -> threading.Event:
        """Hand ``mesh``, just written to the watched file, to the next ``poll()``; the event is
        set once it has been handed over. The file as it is now counts as loaded: not read again."""
        taken = threading.Event()
        with self._lock:
            self._ready, self._taken = mesh, taken
            self._stamp, self._pending = self._now(), None
        return taken

    def _load(self) -> None:
        try:
            mesh = load_background(self.spec, self.resolve)
        except Exception as exc:  # a bad file keeps the old background; say so once
            msg = f"render.background: {exc}"
            self.errors.append(msg)
            log.warning("%s; the previous background stays", msg)
            return
        with self._lock:
            self._ready = mesh
        self.reloads += 1
        log.info("render.background: %s loaded (%d triangles)", self.path, len(mesh.faces))
