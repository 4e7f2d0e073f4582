"""Headless OpenGL selection for MuJoCo's offscreen renderer.

MuJoCo picks its OpenGL platform from ``MUJOCO_GL`` when ``mujoco`` is first
imported, and cannot switch afterwards. :func:`select_backend` therefore runs
before any ``import mujoco`` in tacimag: it keeps a user's choice, otherwise it
probes EGL, then OSMesa, each in a throw-away subprocess, and exports the first
that can create a context (child processes, e.g. collection workers, inherit
it and skip the probe).
"""

from __future__ import annotations

import os
import subprocess
import sys

BACKENDS = ("egl", "osmesa")
PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
}
_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco/>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.render()\n"
    "print('ok')\n"
)


class RenderingUnavailable(RuntimeError):
    """No headless OpenGL platform works on this machine."""


def _probe(backend: str) -> bool:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        out = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return out.returncode == 0 and "ok" in out.stdout


def select_backend() -> str:
    """Return the OpenGL platform MuJoCo will use, choosing one if needed.

    Raises:
        RenderingUnavailable: neither EGL nor OSMesa works; the message names
            the Debian packages that provide them.
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
        return chosen
    if "mujoco" in sys.modules:
        raise RenderingUnavailable(
            "mujoco was imported before tacimag chose an OpenGL platform; "
            "set MUJOCO_GL=egl (or osmesa) before importing mujoco"
        )
    for backend in BACKENDS:
        if _probe(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            return backend
    raise RenderingUnavailable(
        "no headless OpenGL for MuJoCo: neither EGL nor OSMesa could create a context; "
        f"install the Debian packages {PACKAGES['egl']} (EGL) or {PACKAGES['osmesa']} (OSMesa)"
    )
