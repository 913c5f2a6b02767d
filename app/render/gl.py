"""Which off-screen OpenGL platform MuJoCo renders with (EGL, else OSMesa), settled before mujoco is imported."""

from __future__ import annotations

import os
import subprocess
import sys

GL_BACKENDS = ("egl", "osmesa")
GL_PACKAGES = "libegl1 libgl1-mesa-dri (EGL) or libosmesa6 libgl1-mesa-dri (OSMesa)"

# A 1x1 render of an empty model: cheap, but loads the GL platform the way the worker will.
_GL_PROBE = (
    "import mujoco; r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 8, 8); r.render(); r.close()"
)


def select_gl_backend(candidates: tuple[str, ...] = GL_BACKENDS) -> str:
    """Settle ``MUJOCO_GL`` once for this process and its children: the first backend that renders."""
    current = os.environ.get("MUJOCO_GL", "")
    if current or "mujoco" in sys.modules:
        # Chosen already (by the user, a parent process or an earlier import); mujoco cannot switch now.
        return current
    errors = []
    for backend in candidates:
        # A subprocess, because a failed GL platform cannot be unloaded from this interpreter.
        probe = subprocess.run(
            [sys.executable, "-c", _GL_PROBE],
            env={**os.environ, "MUJOCO_GL": backend},
            capture_output=True,
            text=True,
            timeout=120,
        )
        if probe.returncode == 0:
            os.environ["MUJOCO_GL"] = backend
            return backend
        errors.append(f"{backend}: {probe.stderr.strip().splitlines()[-1:] or ['exit ' + str(probe.returncode)]}")
    raise RuntimeError(
        f"no off-screen OpenGL for MuJoCo ({'; '.join(errors)}); install the Debian packages {GL_PACKAGES}"
    )
