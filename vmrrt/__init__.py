"""vmrrt: robust sampling-based planning in the visual-motor space and uncalibrated visual servoing.

The public API, in one screen. Two sides: ``vmrrt.model_free`` (memory, estimators, validity,
planner, servo) sees only an observer ``(key, q) -> y`` and the model-free ``Spec``; ``vmrrt.world``
(``World``, ``load_scene``, ``scenegen``, grading) simulates the camera and grades results.
``vmrrt.app`` joins them (``plan`` on a scene, ``run``, ``sweep`` into an OMPL benchmark database,
``report``, the CLI, the demo). Importing vmrrt turns on JAX's persistent compilation cache
(``vmrrt.compile_cache``: ``VMRRT_CACHE_DIR`` moves it, ``VMRRT_CACHE_DIR=`` turns it off), and, imported
before JAX, asks for one JAX device per CPU core (``vmrrt.cpu_devices``: ``VMRRT_CPU_DEVICES=1`` keeps one).
"""

import ctypes.util as _ctypes_util
import os as _os

# MuJoCo picks its OpenGL platform when it loads: default to EGL (software on CPU machines) for
# offscreen rendering where an EGL library exists; elsewhere leave rendering off.
_os.environ.setdefault("MUJOCO_GL", "egl" if _ctypes_util.find_library("EGL") else "disabled")

# One JAX device per CPU core, asked for before JAX starts (vmrrt.cpu_devices: VMRRT_CPU_DEVICES=1 keeps one),
# so that a batch of plans runs on every core.
from vmrrt import cpu_devices as _cpu_devices

_cpu_devices.configure()

# JAX's persistent compilation cache, on before anything compiles, so a second process loads what
# the first compiled.
from vmrrt import compile_cache as _compile_cache

_compile_cache.enable()

from vmrrt.types import Observation, Observer, Reason, Spec
from vmrrt.world.scene import Scene, SceneError, load_scene
from vmrrt.world.camera import World
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.estimate import Estimate, estimate_jacobians
from vmrrt.model_free.jacobian import broyden
from vmrrt.model_free.explore import explore
from vmrrt.model_free.validity import check_edges, check_points
from vmrrt.model_free.planner import Plan, PlannerSettings, plan_batch_with, plan_with
from vmrrt.model_free.servo import ServoSettings, Stop
from vmrrt.world.grade import Outcome
from vmrrt.app.simulate import plan, plan_batch
from vmrrt.app.run import RunResult, run
from vmrrt.app.driver import sweep
from vmrrt.app.report import report

__all__ = [
    "Observation", "Observer", "Reason", "Spec",
    "Scene", "SceneError", "load_scene", "World",
    "Memory", "Estimate", "estimate_jacobians", "broyden", "explore",
    "check_points", "check_edges",
    "Plan", "PlannerSettings", "plan", "plan_with", "plan_batch", "plan_batch_with",
    "ServoSettings", "Stop", "Outcome", "RunResult", "run", "sweep", "report",
]
