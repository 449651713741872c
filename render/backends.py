"""OpenGL backends for offscreen rendering: EGL (default) and OSMesa.

PyOpenGL picks its platform from ``PYOPENGL_PLATFORM`` when ``OpenGL`` is
first imported, so a process can use one backend only; :func:`activate` sets
it and refuses a switch once OpenGL is loaded. Availability is probed in a
subprocess (:func:`probe`), which also reports the GL vendor, renderer and
version that end up in the dataset manifest.

* ``egl``: Mesa's llvmpipe on a CPU, the NVIDIA driver on a GPU. Does not leak.
* ``osmesa``: Mesa's off-screen software renderer. pyrender's OSMesa path
  leaks shader programs unless PyOpenGL's context ids are made stable, which
  the engine does (:func:`pvbench.render.engine._stable_osmesa_context_ids`,
  docs/rendering.md); workers are still recycled every
  :data:`OSMESA_RENDERS_PER_WORKER` images as a safety net.
"""

from __future__ import annotations

import atexit
import ctypes.util
import functools
import json
import os
import subprocess
import sys

from pvbench.errors import PvbenchError

BACKENDS = ("egl", "osmesa")

#: Images a worker renders on OSMesa before it is replaced (a safety net: the leak is fixed).
OSMESA_RENDERS_PER_WORKER = 400

_INSTALL_HINT = {
    "egl": "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri (or an NVIDIA driver with EGL)",
    "osmesa": "apt-get install libosmesa6",
}
_LIBRARY = {"egl": "EGL", "osmesa": "OSMesa"}

_PROBE = r"""
import json, os, sys
os.environ["PYOPENGL_PLATFORM"] = sys.argv[1]
import pyrender
r = pyrender.OffscreenRenderer(8, 8)
from OpenGL import GL
def s(x):
    v = GL.glGetString(x)
    return v.decode() if v else None
print(json.dumps({"backend": sys.argv[1], "gl_vendor": s(GL.GL_VENDOR), "gl_renderer": s(GL.GL_RENDERER), "gl_version": s(GL.GL_VERSION)}))
r.delete()
"""


#: Probes started ahead of need by :func:`prefetch`, by backend.
_PENDING: dict[str, subprocess.Popen] = {}


def _start_probe(backend: str) -> subprocess.Popen:
    env = dict(os.environ, PYOPENGL_PLATFORM=backend)
    return subprocess.Popen([sys.executable, "-c", _PROBE, backend], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def _stop_pending() -> None:
    for proc in _PENDING.values():
        proc.kill()
        proc.wait()
    _PENDING.clear()


atexit.register(_stop_pending)


def prefetch(requested: str = "auto") -> None:
    """Start probing the backend that ``resolve(requested)`` asks for first, in the background.

    The probe is a Python process that imports pyrender and creates a
    context (about 1.5 s on a CPU); a command that will render calls this
    before its own imports so that the two overlap. :func:`probe` then waits
    for that process instead of starting one; a probe never asked for is
    stopped at exit.
    """
    backend = BACKENDS[0] if requested == "auto" else requested
    if backend not in BACKENDS or backend in _PENDING or ctypes.util.find_library(_LIBRARY[backend]) is None:
        return
    _PENDING[backend] = _start_probe(backend)


@functools.lru_cache(maxsize=None)
def probe(backend: str) -> dict | str:
    """GL info ``{"backend", "gl_vendor", "gl_renderer", "gl_version"}``, or why it is unavailable."""
    if backend not in BACKENDS:
        return f"unknown backend '{backend}'"
    if ctypes.util.find_library(_LIBRARY[backend]) is None:
        return f"lib{_LIBRARY[backend]} not found (install: {_INSTALL_HINT[backend]})"
    proc = _PENDING.pop(backend, None) or _start_probe(backend)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return "creating a context timed out"
    if proc.returncode != 0:
        last = (stderr.strip().splitlines() or ["no output"])[-1]
        return f"cannot create an offscreen context ({last}); install: {_INSTALL_HINT[backend]}"
    return json.loads(stdout.strip().splitlines()[-1])


def available_backends() -> list[str]:
    """The backends that can create a context on this machine."""
    return [b for b in BACKENDS if isinstance(probe(b), dict)]


def resolve(requested: str = "auto") -> dict:
    """GL info of the requested backend (``auto``: EGL, else OSMesa).

    Raises:
        PvbenchError: unknown or unavailable backend, naming those that work and
            how to install the missing one.
    """
    if requested == "auto":
        for b in BACKENDS:
            info = probe(b)
            if isinstance(info, dict):
                return info
        reasons = "; ".join(f"{b}: {probe(b)}" for b in BACKENDS)
        raise PvbenchError(f"no OpenGL backend works on this machine ({reasons})")
    if requested not in BACKENDS:
        raise PvbenchError(f"unknown backend '{requested}'; expected one of auto, {', '.join(BACKENDS)}")
    info = probe(requested)
    if isinstance(info, str):
        others = [b for b in available_backends() if b != requested]
        alt = f"; available: {', '.join(others)}" if others else "; no other backend works either"
        raise PvbenchError(f"backend '{requested}' is not available: {info}{alt}")
    return info


def activate(backend: str) -> None:
    """Select ``backend`` for this process before OpenGL is imported."""
    current = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL" in sys.modules and current != backend:
        raise PvbenchError(
            f"this process already loaded OpenGL for '{current}'; cannot switch to '{backend}' "
            "(render with that backend in a new process)"
        )
    os.environ["PYOPENGL_PLATFORM"] = backend
    os.environ["MUJOCO_GL"] = backend  # MuJoCo's renderer uses the same PyOpenGL platform
    # Mesa's llvmpipe rasterises in helper threads (one per core) by default.
    # pvbench's passes are small (a model's screen box) and each ends in a
    # read-back that waits for them, so the hand-off costs more than the threads
    # gain, and N render workers would each start N threads on N cores:
    # rasterising in the calling thread is faster here (2 cores: 1 worker 80.8
    # vs 86.1 ms per image). The images are the same bit for bit (tested). A
    # user's own LP_NUM_THREADS wins; GPU drivers ignore it.
    os.environ.setdefault("LP_NUM_THREADS", "0")
