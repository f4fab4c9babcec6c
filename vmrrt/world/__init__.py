"""The world side: the simulated robot and camera of a scene, and the ground truth that grades results.

``scene`` loads an MJCF file into a ``Scene`` (its model-free ``Spec`` is what the planning side may
know); ``kinematics`` reduces MJX to what the camera needs; ``camera`` is the batched MJX ``World``
(``observer()`` for the planning side, ``observe`` and ground truth for grading); ``truth`` is the
float64 C-MuJoCo reference; ``scenegen`` makes seeded variants; ``grade`` grades rollouts; ``render``
draws the camera's view with MuJoCo's renderer.
"""

from vmrrt.world.camera import World
from vmrrt.world.scene import Scene, SceneError, load_scene

__all__ = ["World", "Scene", "SceneError", "load_scene"]
