"""The process's one off-screen OpenGL context (moderngl over EGL), created on first use."""

from __future__ import annotations

import threading

from ..errors import RenderError

DEBIAN_PACKAGES = "libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgbm1"
_INSTALL_HINT = (f"off-screen rendering needs EGL (Mesa); install the Debian packages {DEBIAN_PACKAGES} "
                 f"with: sudo apt-get install -y {DEBIAN_PACKAGES}")

_lock = threading.Lock()
_context = None


def get_context():
    """The moderngl context of this process, created lazily with ``backend="egl"``.

    Raises RenderError naming the packages to install when EGL cannot be opened.
    """
    global _context
    with _lock:
        if _context is None:
            try:
                import moderngl
            except ImportError as exc:  # the Python package itself is missing
                raise RenderError(f"the Python package moderngl is missing ({exc}); "
                                  "run 'make test' or pip install moderngl") from exc
            try:
                _context = moderngl.create_standalone_context(backend="egl")
            except Exception as exc:  # moderngl/glcontext raise plain Exceptions here
                raise RenderError(f"{_INSTALL_HINT} (EGL said: {exc})") from exc
        return _context


def renderer_name() -> str:
    """The GL_RENDERER string of the process's context (e.g. "llvmpipe (LLVM 15.0.6, 256 bits)")."""
    return str(get_context().info["GL_RENDERER"])
