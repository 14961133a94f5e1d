"""The off-screen OpenGL context (moderngl on EGL, Mesa's llvmpipe on a box without GPU).

Creating a context is the one place where a missing system library shows up;
the error names the Debian package that provides it.
"""
from __future__ import annotations

import ctypes
import threading

import moderngl

from appliance.errors import RenderError

# (fragment of the EGL/GL error, the apt package that fixes it)
_MISSING = [
    ("libGL.so", "libgl1"),
    ("libEGL.so", "libegl1"),
    ("found 0 devices", "libegl-mesa0"),
    ("eglInitialize failed", "libgl1-mesa-dri"),
    ("swrast", "libgl1-mesa-dri"),
]
_lock = threading.Lock()
_shared: moderngl.Context | None = None


def create_context(**libs: str) -> moderngl.Context:
    """A new standalone EGL context (OpenGL 3.3 core). ``libs`` (libgl=, libegl=)
    name the libraries to load, for tests of the error messages."""
    try:
        return moderngl.create_standalone_context(backend="egl", require=330, **libs)
    except Exception as exc:  # moderngl raises plain Exception subclasses here
        text = str(exc)
        for fragment, package in _MISSING:
            if fragment in text:
                raise RenderError(
                    f"cannot create the off-screen EGL context: {text.strip()}; "
                    f"install the Mesa package with `apt-get install {package}` "
                    f"(all of: libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri)") from None
        raise RenderError(f"cannot create the off-screen EGL context: {text.strip()} "
                          f"(check Mesa: apt-get install libegl1 libgl1 libegl-mesa0 "
                          f"libgl1-mesa-dri)") from None


def shared_context() -> moderngl.Context:
    """One process-wide context for callers that do not need their own thread."""
    global _shared
    with _lock:
        if _shared is None:
            _shared = create_context()
        return _shared


_finish = None


def finish() -> None:
    """glFinish without the GIL. moderngl holds the GIL while it waits for llvmpipe to draw (in
    ``fbo.read``), which stalls the detect thread; a ctypes call lets go of it. Call it with the
    context current, before reading pixels; where EGL cannot be loaded, the read waits instead."""
    global _finish
    if _finish is None:
        try:
            egl = ctypes.CDLL("libEGL.so.1")
            egl.eglGetProcAddress.restype = ctypes.c_void_p
            egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
            addr = egl.eglGetProcAddress(b"glFinish")
            _finish = ctypes.CFUNCTYPE(None)(addr) if addr else (lambda: None)
        except OSError:
            _finish = lambda: None  # noqa: E731
    _finish()
