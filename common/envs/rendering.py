"""Off-screen rendering: which GL backend MuJoCo should use here, and whether it can make a context at all.

MuJoCo picks its GL backend (``MUJOCO_GL``: egl, osmesa or glfw) when it is first imported, and a machine without the
backend's system library fails deep inside PyOpenGL with a page of tracebacks (``NullFunctionError: Attempt to call an
undefined function OSMesaCreateContextExt``). `offscreen_gl_problem()` asks once, in a child process, whether a
context can be made, and returns one line saying what is missing and how to install it, or None when rendering works.
`coop eval --video/--frames` and the rendering tests (tests/conftest.py, `requires_gl`) use it.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

INSTALL_HINT = {
    "osmesa": "install the OSMesa library (Debian/Ubuntu: apt-get install -y libosmesa6 libgl1)",
    "egl": "install the EGL library and a GPU driver (Debian/Ubuntu: apt-get install -y libegl1), or use MUJOCO_GL=osmesa",
    "glfw": "glfw needs a display; on a headless machine use MUJOCO_GL=osmesa (apt-get install -y libosmesa6 libgl1)",
}

_PROBE = """
import mujoco
ctx = mujoco.GLContext(16, 16)
ctx.make_current()
ctx.free()
print("GL_OK")
"""


def default_gl_backend() -> str:
    """MuJoCo's off-screen backend: EGL where an NVIDIA GPU is visible, software OSMesa otherwise."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    has_gpu = os.path.exists("/dev/nvidiactl") and visible not in ("", "-1")
    return "egl" if has_gpu else "osmesa"


def rendering_env(environ: dict[str, str] | None = None) -> dict[str, str]:
    """`environ` (default: this process's) with MUJOCO_GL and PYOPENGL_PLATFORM set for off-screen rendering; values
    already there are kept."""
    env = dict(os.environ if environ is None else environ)
    env.setdefault("MUJOCO_GL", default_gl_backend())
    if env["MUJOCO_GL"] in ("osmesa", "egl"):
        env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    return env


@functools.lru_cache(maxsize=8)
def _probe(backend: str, platform: str) -> str | None:
    env = {**os.environ, "MUJOCO_GL": backend}
    if platform:
        env["PYOPENGL_PLATFORM"] = platform
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60
        )
    except subprocess.TimeoutExpired:
        return f"off-screen rendering: MUJOCO_GL={backend} did not make a GL context within 60 s"
    if "GL_OK" in proc.stdout:
        return None
    last = next((line for line in reversed(proc.stderr.strip().splitlines()) if line.strip()), "no message")
    hint = INSTALL_HINT.get(backend, "set MUJOCO_GL to egl, osmesa or glfw")
    return f"off-screen rendering: MUJOCO_GL={backend} cannot make a GL context ({last.strip()[:160]}); {hint}"


def offscreen_gl_problem(environ: dict[str, str] | None = None) -> str | None:
    """None if MuJoCo can render off-screen with the backend `rendering_env(environ)` selects, else one line that
    says what is missing and how to install it. Probed once per backend, in a child process (about a second)."""
    env = rendering_env(environ)
    return _probe(env["MUJOCO_GL"], env.get("PYOPENGL_PLATFORM", ""))


def release_gl(env) -> int:
    """Free a closed gymnasium MuJoCo env's off-screen GL contexts now, while the GL modules are still alive.

    gymnasium's `MujocoRenderer.close()` frees its viewers' contexts but keeps the viewer objects; their `__del__`
    frees again at interpreter exit, when mujoco's osmesa module is torn down, and prints "Exception ignored ...
    'NoneType' object has no attribute 'OSMesaDestroyContext'". Dropping them here (after `env.close()`) makes that
    second free run while it still works. Returns the number of viewers dropped (0 for envs without them).
    """
    import gc

    renderer = getattr(getattr(env, "unwrapped", env), "mujoco_renderer", None)
    viewers = getattr(renderer, "_viewers", None)
    if not isinstance(viewers, dict) or not viewers:
        return 0
    n = len(viewers)
    viewers.clear()
    if getattr(renderer, "viewer", None) is not None:
        renderer.viewer = None
    gc.collect()
    return n
