"""Headless MuJoCo rendering on the CPU: GL backend selection and the fast render settings.

MuJoCo picks its OpenGL platform once, from ``MUJOCO_GL``, when ``mujoco`` is first imported, and
PyOpenGL cannot switch platforms inside a running process. So :func:`ensure_gl_backend` must run before
``mujoco`` is imported (``vlashield.envs`` calls it on import). With ``MUJOCO_GL`` unset and no display it
probes ``egl`` and then ``osmesa`` in a short subprocess and exports the first that can create a context;
children (workers) inherit the choice and skip the probe.

Default MuJoCo visual settings cost ~10x on a software renderer (a 4096^2 shadow map alone is ~40 ms a
frame); :func:`apply_fast_render_settings` turns off shadows, reflections and multisampling.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import weakref
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "CameraRenderer",
    "RenderBackendError",
    "apply_fast_render_settings",
    "ensure_gl_backend",
]

_PROBE = "import mujoco\nctx = mujoco.GLContext(8, 8)\nctx.make_current()\nctx.free()\n"
_HEADLESS_CANDIDATES = ("egl", "osmesa")


class RenderBackendError(RuntimeError):
    """No OpenGL platform could create an offscreen context."""


def _backend_works(name: str) -> tuple[bool, str]:
    env = {**os.environ, "MUJOCO_GL": name, "PYOPENGL_PLATFORM": name}
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120
    )
    lines = proc.stderr.strip().splitlines()
    return proc.returncode == 0, lines[-1] if lines else ""


def ensure_gl_backend() -> str:
    """Choose and export a working ``MUJOCO_GL`` backend; returns its name.

    A value the user set is respected as is. Raises :class:`RenderBackendError` naming what was tried and
    how to fix it when no headless backend starts.
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        if chosen in _HEADLESS_CANDIDATES:
            os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
        return chosen
    if "mujoco" in sys.modules:
        # Too late to choose: mujoco was imported before vlashield.envs and has made its own choice.
        return "default"
    errors = []
    for name in _HEADLESS_CANDIDATES:
        ok, err = _backend_works(name)
        if ok:
            os.environ["MUJOCO_GL"] = name
            os.environ["PYOPENGL_PLATFORM"] = name
            return name
        errors.append(f"{name}: {err or 'failed'}")
    raise RenderBackendError(
        "No headless OpenGL backend could start (tried " + "; ".join(errors) + "). "
        "Install Mesa's EGL (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) "
        "or OSMesa (apt-get install libosmesa6), or set MUJOCO_GL to a backend that works here."
    )


def apply_fast_render_settings(model: mujoco.MjModel) -> None:
    """Turn off shadows, reflections and multisampling on ``model``, in place.

    Must run before the first renderer for ``model`` is created (offscreen samples size the GL buffers).
    """
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0
    model.vis.quality.offsamples = 0


_LIVE_RENDERERS: weakref.WeakSet[CameraRenderer] = weakref.WeakSet()


def _close_live_renderers() -> None:
    # Free GL contexts before interpreter teardown, where MuJoCo's finalisers would raise EGL errors.
    for renderer in list(_LIVE_RENDERERS):
        renderer.close()


class CameraRenderer:
    """Renders named model cameras to ``(H, W, 3)`` uint8 RGB images, right way up.

    MuJoCo's offscreen buffer follows OpenGL's bottom-left origin, so rows are flipped once here; every
    image that leaves this class has row 0 at the top. Call :meth:`close` (or use as a context manager)
    to free the GL context deterministically.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        import mujoco

        self._renderer = mujoco.Renderer(model, height=height, width=width)
        self.height, self.width = height, width
        if not _LIVE_RENDERERS:
            # Registered after mujoco's own EGL/OSMesa exit handler, so it runs before it (atexit is LIFO).
            atexit.unregister(_close_live_renderers)
            atexit.register(_close_live_renderers)
        _LIVE_RENDERERS.add(self)

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """Render ``camera`` for the current ``data``: ``(H, W, 3)`` uint8."""
        self._renderer.update_scene(data, camera=camera)
        return np.ascontiguousarray(self._renderer.render()[::-1])

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> CameraRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
