"""The one cache of simulated worlds: scenes by path, worlds by (scene content, noise, outlier ratio).

``vmrrt.plan`` and ``vmrrt.run`` both take their ``World`` from ``world_for``, so a scene loaded
twice, or planned and then executed, measures through one world and its compiled camera.
"""

from __future__ import annotations

import collections
import functools
import os

from vmrrt.world.camera import World, scene_key
from vmrrt.world.scene import Scene, load_scene


class LRU:
    """A small least-recently-used cache of compiled functions and worlds, keyed on the scene's content."""

    def __init__(self, maxsize: int, evict=None):
        self.maxsize, self.items, self.evict = maxsize, collections.OrderedDict(), evict

    def get(self, key, make):
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        value = self.items[key] = make()
        if len(self.items) > self.maxsize:
            _, old = self.items.popitem(last=False)
            if self.evict is not None:
                self.evict(old)
        return value

    def clear(self):
        while self.items:
            _, old = self.items.popitem(last=False)
            if self.evict is not None:
                self.evict(old)


_WORLDS = LRU(16)


@functools.lru_cache(maxsize=16)
def _scene(path: str, mtime_ns: int) -> Scene:
    return load_scene(path)


def resolve_scene(scene) -> Scene:
    """A ``Scene`` from a ``Scene`` or an MJCF path (paths are loaded once per file version and cached)."""
    if isinstance(scene, Scene):
        return scene
    if isinstance(scene, (str, os.PathLike)):
        path = os.path.abspath(os.fspath(scene))
        return _scene(path, os.stat(path).st_mtime_ns if os.path.exists(path) else -1)
    raise ValueError(f"scene must be a Scene or a path to an MJCF file, got {type(scene).__name__}")


def world_for(scene, noise_px: float = 0.0, outlier_ratio: float = 0.0) -> World:
    """The cached ``World`` of a scene (``Scene`` or path), noise and outlier ratio.

    Keyed on the scene's content (``vmrrt.world.camera.scene_key``), not on the ``Scene`` object: a
    scene loaded again gets the same world and so the same compiled functions.
    """
    sc = resolve_scene(scene)
    World(sc, noise_px, outlier_ratio)  # validates noise and outliers before anything is cached
    key = (scene_key(sc), float(noise_px), float(outlier_ratio))
    return _WORLDS.get(key, lambda: World(sc, float(noise_px), float(outlier_ratio)))


CAMERAS = ("simulated", "rendered")
_RENDERED = LRU(4, evict=lambda cam: cam.close())  # a renderer's GL context is freed here, never by the garbage collector


def close_rendered() -> None:
    """Closes the rendered cameras ``observer_for`` keeps (their GL contexts); later calls make new ones."""
    _RENDERED.clear()


def observer_for(scene, camera: str = "simulated", noise_px: float = 0.0, outlier_ratio: float = 0.0):
    """The planning side's camera of a scene: the simulated world's ``observer()`` (a JAX function), or
    the rendered camera (``vmrrt.world.rendered.RenderedCamera``: MuJoCo renders, a tracker finds the
    markers; a host function). The rendered camera's noise and outliers are its tracker's own, so it
    takes no ``noise_px`` or ``outlier_ratio``."""
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
    if camera == "simulated":
        return world_for(scene, noise_px, outlier_ratio).observer()
    if noise_px or outlier_ratio:
        raise ValueError("the rendered camera's noise and outliers come from its tracker: give noise_px = outlier_ratio = 0")
    from vmrrt.world.rendered import RenderedCamera  # OpenCV and the renderer load only when used

    sc = resolve_scene(scene)
    return _RENDERED.get(scene_key(sc), lambda: RenderedCamera(sc))


__all__ = ["CAMERAS", "LRU", "close_rendered", "observer_for", "resolve_scene", "world_for"]
