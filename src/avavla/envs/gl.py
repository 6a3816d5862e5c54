"""Choose MuJoCo's OpenGL backend from environment variables, before `mujoco` is imported.

Kept free of heavy imports so test setup and entry points can call it first.
"""

from __future__ import annotations

import os
import shutil
import sys
import warnings


def has_gpu() -> bool:
    return os.path.exists("/dev/nvidia0") or shutil.which("nvidia-smi") is not None


def configure_gl_defaults() -> None:
    """EGL on GPU machines; OSMesa with llvmpipe otherwise (EGL fails without a GPU, softpipe is ~20x slower).

    Only fills variables the user has not set.
    """
    if "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ:
        warnings.warn(
            "mujoco was imported before avavla.envs chose a GL backend; off-screen rendering may fail. "
            "Import avavla.envs first or set MUJOCO_GL=osmesa (CPU) / egl (GPU).",
            stacklevel=2,
        )
    if has_gpu():
        os.environ.setdefault("MUJOCO_GL", "egl")
    else:
        os.environ.setdefault("MUJOCO_GL", "osmesa")
        os.environ.setdefault("GALLIUM_DRIVER", "llvmpipe")
