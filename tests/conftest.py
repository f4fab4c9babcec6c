"""Session fixtures shared by all tests: scenes and worlds are loaded (and compiled) once."""

import os

import atexit
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo's offscreen renderer; must be set before mujoco loads
# JAX's persistent compilation cache (vmrrt.compile_cache, on when vmrrt is imported) of the test processes
# and of every subprocess they start (sweep workers; the cache tests' own processes set their own): a fresh
# folder per test session, never the user's, made by the pytest-xdist controller (or the one process without
# xdist), shared by its workers and removed at exit. Set before vmrrt is imported.
if "PYTEST_XDIST_WORKER" not in os.environ or "VMRRT_CACHE_DIR" not in os.environ:
    os.environ["VMRRT_CACHE_DIR"] = tempfile.mkdtemp(prefix="vmrrt-test-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["VMRRT_CACHE_DIR"], ignore_errors=True)
# The test processes import JAX first, so they keep one CPU device (vmrrt.cpu_devices leaves XLA alone); the
# processes they start (the vmrrt command, sweep workers) are given the same count, so that their rows and
# plans equal the in-process ones. tests/test_cpu_devices.py tests the default, one device per core.
os.environ.setdefault("VMRRT_CPU_DEVICES", "1")

import jax
import numpy as np
import pytest

from vmrrt.world.scene import load_scene
from vmrrt.world.camera import World

SCENES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes")
FLAGSHIP = os.path.join(SCENES, "wam_occlusion.xml")
FREE = os.path.join(SCENES, "wam_free.xml")
BLOCKED = os.path.join(SCENES, "wam_blocked.xml")


# make test runs two pytest-xdist workers (--dist loadgroup): the tests of a file stay on one worker (its
# module fixtures and compiled programs are made once), and files that share the session's flagship plans
# form one group. Longest groups first, so that the two workers end together.
SHARED_GROUPS = {"test_planner_stats.py": "flagship_plans", "test_servo_run.py": "flagship_plans"}
# test_planner_modes.py before test_plan_batch.py: a 4-slot batch finishes its last plan with the single plan's
# program (batch._planned), which the modes' device plans leave in the session's persistent cache
LONGEST = ("flagship_plans", "test_planner.py", "test_planner_modes.py", "test_plan_batch.py", "test_cli.py",
           "test_sweep_run.py", "test_bench_smoke.py", "test_rendered.py")  # minutes each on 2 cores (make test's --durations)


def pytest_collection_modifyitems(config, items):
    group = {item: SHARED_GROUPS.get(item.path.name, item.path.name) for item in items}
    rank = {g: i for i, g in enumerate(LONGEST)}
    items.sort(key=lambda item: rank.get(group[item], len(LONGEST)))  # stable: a file's own order stays
    for item in items:
        item.add_marker(pytest.mark.xdist_group(group[item]))


def _mappings() -> int:
    """Memory mappings of this process (Linux), 0 where /proc is not there."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _max_mappings() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


@pytest.fixture(autouse=True)
def _bounded_code_mappings():
    """XLA's CPU backend maps each compiled kernel's code on its own (one planner round: ~2700 mappings), and
    a process past the kernel's ``vm.max_map_count`` (65530 by default) segfaults in its next compilation:
    the whole suite in one process gets there. Before a test, past half that count, the compiled programs are
    dropped (``jax.clear_caches``: the mappings go with them); later tests compile what they need again."""
    if _mappings() > _max_mappings() // 2:
        jax.clear_caches()
    yield


@pytest.fixture(scope="session")
def flagship():
    return load_scene(FLAGSHIP)


@pytest.fixture(scope="session")
def free_scene():
    return load_scene(FREE)


@pytest.fixture(scope="session")
def blocked_scene():
    return load_scene(BLOCKED)


@pytest.fixture(scope="session")
def flagship_plans(flagship):
    """``get(outliers, estimator="tukey")``: the flagship's plans of seeds 0-29 at 0.5 px noise, one batch
    (``vmrrt.plan_batch``), planned once per session (the statistical and planned-execution tests share them)."""
    import vmrrt

    cache = {}

    def get(outliers: float, estimator: str = "tukey"):
        key = (float(outliers), estimator)
        if key not in cache:
            cache[key] = vmrrt.plan_batch(flagship, seeds=range(30), outlier_ratio=outliers, noise_px=0.5,
                                          estimator=estimator)
        return cache[key]

    return get


@pytest.fixture(scope="session")
def world(flagship):
    """Noise-free, outlier-free world of the flagship scene."""
    return World(flagship)


def around(scene, n, spread=0.3, seed=0):
    """n configurations uniform in a box of half-width ``spread`` around the start and goal keyframes."""
    rng = np.random.default_rng(seed)
    centre = np.where(rng.random((n, 1)) < 0.5, scene.start_q, scene.goal_q)
    lo, hi = scene.spec.limits
    return np.clip(centre + rng.uniform(-spread, spread, (n, scene.spec.nq)), lo, hi).astype(np.float32)
