"""vmrrt: robust sampling-based planning in the visual-motor space and uncalibrated visual servoing.

The public API, in one screen. The planning side (memory, estimators, validity, planner, servo)
sees only an observer ``(key, q) -> y`` and the model-free ``Spec``; the world side (``World``,
``load_scene``, ``scenegen``) simulates the camera and grades results.
"""

import ctypes.util as _ctypes_util
import os as _os

# MuJoCo picks its OpenGL platform when it loads: default to EGL (software on CPU machines) for
# offscreen rendering where an EGL library exists; elsewhere leave rendering off.
_os.environ.setdefault("MUJOCO_GL", "egl" if _ctypes_util.find_library("EGL") else "disabled")

from vmrrt.types import Observation, Reason, Spec
from vmrrt.scene import Scene, SceneError, load_scene
from vmrrt.world import World
from vmrrt.memory import Memory
from vmrrt.estimate import Estimate, estimate_jacobians
from vmrrt.jacobian import broyden
from vmrrt.explore import explore
from vmrrt.validity import check_edges, check_points
from vmrrt.planner import Plan, PlannerSettings, plan, plan_with
from vmrrt.servo import ServoSettings, Stop
from vmrrt.grade import Outcome
from vmrrt.run import RunResult, run  # binds vmrrt.run to the function; the module stays importable by name

__all__ = [
    "Observation", "Reason", "Spec",
    "Scene", "SceneError", "load_scene", "World",
    "Memory", "Estimate", "estimate_jacobians", "broyden", "explore",
    "check_points", "check_edges",
    "Plan", "PlannerSettings", "plan", "plan_with",
    "ServoSettings", "Stop", "Outcome", "RunResult", "run",
]
