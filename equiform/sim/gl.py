"""Headless OpenGL backend selection for MuJoCo rendering.

MuJoCo picks its GL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported, so
:func:`configure_gl` must run before any ``import mujoco`` / ``import robosuite`` (``equiform.sim``
calls it on import). A user's own ``MUJOCO_GL`` always wins; otherwise EGL is preferred (GPU or
Mesa's software EGL) and OSMesa is the fallback.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

# backend -> (shared library to look for, Debian package that provides it)
GL_LIBRARIES: dict[str, tuple[str, str]] = {
    "egl": ("EGL", "libegl1 libgl1-mesa-dri"),
    "osmesa": ("OSMesa", "libosmesa6"),
}
INSTALL_HINT = (
    "headless rendering needs EGL or OSMesa: `apt-get install -y libegl1 libgl1-mesa-dri` (MUJOCO_GL=egl) "
    "or `apt-get install -y libosmesa6` (MUJOCO_GL=osmesa)"
)


_LATE = False


class GLUnavailableError(RuntimeError):
    """No usable OpenGL backend; the message names the Debian package to install."""


def configure_gl() -> str:
    """Set ``MUJOCO_GL`` (unless the user did) and return the backend in use."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    global _LATE
    # mujoco already imported without MUJOCO_GL: it picked GLFW (needs a display); too late to fix here
    _LATE = _LATE or ("mujoco" in sys.modules and not chosen)
    if chosen:
        return chosen
    for backend, (lib, _) in GL_LIBRARIES.items():
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = backend
            # PyOpenGL (used by robosuite) must agree with MuJoCo on the platform.
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    # Leave it unset: physics still works; rendering raises GLUnavailableError with the hint.
    return ""


def gl_error(err: BaseException) -> GLUnavailableError:
    """Wrap a renderer creation failure into an error that says what to install."""
    backend = os.environ.get("MUJOCO_GL", "") or "<unset>"
    pkg = GL_LIBRARIES.get(backend, ("", "libegl1 libgl1-mesa-dri or libosmesa6"))[1]
    if _LATE:
        return GLUnavailableError(
            f"could not create a MuJoCo renderer ({type(err).__name__}: {err}): mujoco was imported before "
            "equiform.sim without MUJOCO_GL set, so it chose GLFW (needs a display); set MUJOCO_GL=egl (or osmesa) "
            f"in the environment or import equiform.sim first; {INSTALL_HINT}"
        )
    return GLUnavailableError(
        f"could not create a MuJoCo renderer with MUJOCO_GL={backend} ({type(err).__name__}: {err}); "
        f"install the Debian package(s) `{pkg}` (apt-get install -y {pkg}); {INSTALL_HINT}"
    )
