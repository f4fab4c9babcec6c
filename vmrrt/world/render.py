"""The camera's view rendered by MuJoCo's offscreen renderer (world side: for pictures only).

Set ``MUJOCO_GL=egl`` (software EGL works on CPU machines) or ``osmesa`` before mujoco loads.
"""

from __future__ import annotations

import mujoco
import numpy as np

from vmrrt.world.scene import Scene


def camera_view(scene: Scene, q: np.ndarray) -> np.ndarray:
    """RGB image of camera ``eye`` at joint angles ``q`` (nq,): (H, W, 3) uint8, row 0 at the top."""
    model = scene.model
    data = mujoco.MjData(model)
    data.qpos[:] = scene.qpos_default
    data.qpos[: scene.spec.nq] = q
    mujoco.mj_forward(model, data)
    width, height = scene.spec.image_size
    with mujoco.Renderer(model, height, width) as renderer:
        renderer.update_scene(data, camera="eye")
        return renderer.render().copy()
