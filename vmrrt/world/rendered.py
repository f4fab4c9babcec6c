"""A camera that sees pixels: the ``eye`` camera rendered by MuJoCo's offscreen renderer, its markers
tracked in each image (``vmrrt.world.tracker``).

The observer ``(key, q) -> y`` renders one image per configuration and returns what the tracker
found there, NaN where it found nothing: no projection of the model enters the readings. It is a
host function (numpy in, numpy out), not a JAX one: the planner runs it in host mode and the servo
steps it frame by frame (``vmrrt.model_free.servo_host``). The key is not used: the renderer is
deterministic, its noise is the tracker's.

Needs ``MUJOCO_GL=egl`` (software EGL on CPU machines) or ``osmesa`` before mujoco loads.
"""

from __future__ import annotations

import atexit
import copy
import weakref

import jax
import mujoco
import numpy as np

from vmrrt.world.scene import Scene
from vmrrt.world.tracker import Tracker

MARKER_GROUP = 3      # the scenes' marker spheres (excluded from rays and contacts)
TRACK_MATERIAL = "track_{}"
_FAST = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX,
         mujoco.mjtRndFlag.mjRND_HAZE)


def scene_tracker(scene: Scene, **kw) -> Tracker:
    """The tracker of a scene's markers: point i's colour is material ``track_<i>`` (None where absent)."""
    m = scene.model
    colours = []
    for i in range(scene.spec.npts):
        mid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, TRACK_MATERIAL.format(i))
        colours.append(None if mid < 0 else tuple(float(c) for c in m.mat_rgba[mid, :3]))
    if all(c is None for c in colours[: scene.spec.ntarget]):
        raise ValueError(f"{scene.path!r}: no target marker materials {TRACK_MATERIAL.format(0)!r}...: the rendered camera "
                         "needs a marker of its own colour at each target point")
    return Tracker(tuple(colours), **kw)


class RenderedCamera:
    """Renders camera ``eye`` and tracks its markers: the observer of a camera that sees pixels.

    Args:
      scene:   a loaded ``Scene`` whose points carry ``track_<i>`` markers
      tracker: a ``Tracker`` (default: ``scene_tracker(scene)``)

    Attributes:
      frames:  images rendered so far
    """

    def __init__(self, scene: Scene, tracker: Tracker | None = None):
        self.scene, self.spec = scene, scene.spec
        self.tracker = tracker or scene_tracker(scene)
        if self.tracker.npts != scene.spec.npts:
            raise ValueError(f"the tracker knows {self.tracker.npts} points, the scene has {scene.spec.npts}")
        self._model = copy.deepcopy(scene.model)
        self._model.vis.quality.offsamples = 0  # no multisampling: 4x fewer fragments in software, same centroids
        self._data = mujoco.MjData(self._model)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 0
        self._option.geomgroup[: MARKER_GROUP + 1] = 1
        self._option.sitegroup[:] = 0
        self._renderer = None
        self.frames = 0

    def render(self, q) -> np.ndarray:
        """RGB image at joint angles ``q`` (nq,): (H, W, 3) uint8, row 0 at the top."""
        if self._renderer is None:
            width, height = self.spec.image_size
            self._renderer = mujoco.Renderer(self._model, height, width)
            _track_open(self)
        d = self._data
        d.qpos[:] = self.scene.qpos_default
        d.qpos[: self.spec.nq] = q
        mujoco.mj_kinematics(self._model, d)
        mujoco.mj_camlight(self._model, d)
        self._renderer.update_scene(d, camera="eye", scene_option=self._option)
        for flag in _FAST:  # software rendering: no shadows, reflections, skybox or haze
            self._renderer.scene.flags[flag] = 0
        self.frames += 1
        return self._renderer.render()

    def __call__(self, key, q) -> np.ndarray:
        """Tracked readings of a batch: ``q`` (B, nq) -> y (B, ny) float32, NaN where a point is not found."""
        if isinstance(q, jax.core.Tracer):
            raise TypeError("the rendered camera renders images on the host: it cannot be traced by jit or vmap "
                            "(plan with it in host mode)")
        q = np.asarray(q, np.float64)
        if q.ndim != 2 or q.shape[1] != self.spec.nq:
            raise ValueError(f"q must have shape (B, {self.spec.nq}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q contains NaN or inf joint angles")
        return np.stack([self.tracker(self.render(qi)) for qi in q]).astype(np.float32) if len(q) else \
            np.zeros((0, self.spec.ny), np.float32)

    def close(self):
        """Frees the renderer (its GL context); the next frame makes a new one."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


_OPEN: "weakref.WeakSet[RenderedCamera]" = weakref.WeakSet()  # cameras with a live renderer
_HOOKED: list = []  # the exit hook is registered


def _close_open() -> None:
    for cam in list(_OPEN):
        cam.close()


def _track_open(cam: RenderedCamera) -> None:
    """Remembers a camera with a live renderer; the first one registers the exit hook that closes them all.

    MuJoCo terminates its EGL display in an exit hook of its own, registered when the first context
    is made; this one, registered after it, runs before it (exit hooks run last in, first out), so no
    context is freed on a terminated display.
    """
    if not _HOOKED:
        atexit.register(_close_open)
        _HOOKED.append(True)
    _OPEN.add(cam)


__all__ = ["RenderedCamera", "scene_tracker"]
