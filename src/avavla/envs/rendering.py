"""Off-screen camera rendering tuned for CPU speed.

Import this module before anything imports `mujoco`: MuJoCo picks its GL backend at import.
Measured on the project's 2-core machine (docs/architecture.md, "Machine facts"): gymnasium's
default rgb_array path renders ~9.5 frames/s; a `mujoco.Renderer` with shadows, reflections and
MSAA off renders ~128 at 64x64.
"""

from __future__ import annotations

from avavla.envs.gl import configure_gl_defaults

configure_gl_defaults()

import mujoco  # noqa: E402  (the GL backend must be chosen first)
import numpy as np  # noqa: E402

CAMERAS = ("corner2", "corner", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")


class CameraRenderer:
    """Renders uint8 (H, W, 3) images of named model cameras from an `MjData`.

    Owns one `mujoco.Renderer` (one GL context); rebuild it when the model object changes.
    """

    def __init__(self, model: mujoco.MjModel, cameras: tuple[str, ...], size: tuple[int, int]):
        height, width = size
        # The off-screen buffer must hold the image; MuJoCo's default is 640x480.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        # MSAA is read when the GL context is made, so set it before the Renderer exists.
        model.vis.quality.offsamples = 0
        self.model = model
        self.cameras = cameras
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self._renderer.scene.flags[flag] = 0

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{camera: (H, W, 3) uint8}, upright (the raw buffer is flipped in both axes)."""
        images = {}
        for cam in self.cameras:
            self._renderer.update_scene(data, camera=cam)
            images[cam] = np.ascontiguousarray(np.flip(self._renderer.render(), (0, 1)))
        return images

    def close(self) -> None:
        """Free GL resources in this renderer's own context.

        `mujoco.Renderer.close` (mujoco 3.3.0) destroys its GL context first and then frees the
        MjrContext while whichever context is current is bound: with OSMesa that deletes the
        buffers of *another* live renderer, whose images then come out nearly black. Freeing
        the MjrContext first, with our context current, avoids it.
        """
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is None:
            return
        if renderer._gl_context is not None:
            renderer._gl_context.make_current()
        if renderer._mjr_context is not None:
            renderer._mjr_context.free()
            renderer._mjr_context = None
        renderer.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown may have torn down OpenGL already
            pass


def set_camera_fovy(model: mujoco.MjModel, fovy: dict[str, float]) -> None:
    """Override vertical field of view (degrees) per camera; applies at the next render."""
    for cam, value in fovy.items():
        model.cam_fovy[model.camera(cam).id] = value
