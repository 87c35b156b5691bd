"""The MuJoCo simulated face: model, servo dynamics, SimBus and offscreen video.

MuJoCo reads MUJOCO_GL once, when it is first imported, so the GL backend is chosen here,
before any submodule imports mujoco: EGL where libEGL exists, else OSMesa (software).
"""

from __future__ import annotations

import ctypes
import os

from animaface.controller.errors import AnimafaceError

_BACKENDS = ("egl", "osmesa", "glfw", "glx", "disable", "disabled", "off", "")

if "MUJOCO_GL" not in os.environ:
    try:  # dlopen is quick, and it tells whether EGL really loads (find_library would run ldconfig)
        ctypes.CDLL("libEGL.so.1")
        os.environ["MUJOCO_GL"] = "egl"
    except OSError:
        os.environ["MUJOCO_GL"] = "osmesa"
elif os.environ["MUJOCO_GL"].strip().lower() not in _BACKENDS:
    # mujoco itself would raise a bare RuntimeError on import; say what to set instead
    raise AnimafaceError(f"MUJOCO_GL={os.environ['MUJOCO_GL']!r} is not a MuJoCo GL backend; "
                         "set it to egl or osmesa (or unset it)")
