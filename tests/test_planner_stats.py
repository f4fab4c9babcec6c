"""The planner statistically (OMPL style): success over seeded flagship problems, and every
returned path re-checked densely against the world's ground truth.

Ground truth per edge, at >= 20 points along the joint-space segment between waypoints: the
noise-free features of every target point inside the image, no target point hidden by the
obstacle in 3D (ray casts), the joint limits, and no arm-environment contact (C MuJoCo).

These are long runs on a CPU (marked ``slow``; still part of the suite).
"""

import os

import numpy as np
import pytest

import vmrrt
from vmrrt.planner import PlannerSettings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
SEEDS = range(30)
POINTS_PER_EDGE = 20
SETTINGS = PlannerSettings()

# The 120 plans and the planned execution take about 6 minutes on the idle 2-core dev CPU (the
# suite's own tests take 7): run with VMRRT_STATISTICAL=1. Last run (batch 64, trees grown with the
# coarse grow_L = 8 edge check, paths re-checked at L = 16 with path-consistent Jacobians before they
# are accepted): 30/30 solved at 0 % and 20 %, 29/30 at 30 %, every path clean under the re-check;
# least squares at 30 %: 30/30 solved, 6 failing the re-check.
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(os.environ.get("VMRRT_STATISTICAL") != "1",
                                 reason="statistical planner runs: set VMRRT_STATISTICAL=1")]


@pytest.fixture(scope="module")
def scene():
    return vmrrt.load_scene(FLAGSHIP)


@pytest.fixture(scope="module")
def grader(scene):
    return vmrrt.World(scene)


def violations(world, plan) -> list[str]:
    """Ground-truth violations of a plan's path (empty: clean)."""
    spec = world.spec
    lo, hi = spec.limits
    w, h = spec.image_size
    t = np.linspace(0.0, 1.0, POINTS_PER_EDGE)
    q = np.concatenate([a + t[:, None] * (b - a) for a, b in zip(plan.q[:-1], plan.q[1:])]).astype(np.float32)
    out = []
    s = np.asarray(world.features(q))[:, : spec.ns].reshape(len(q), -1, 2)
    if not np.all(np.isfinite(s)) or np.any((s < 0) | (s[..., 0] > w)[..., None] | (s[..., 1] > h)[..., None]):
        out.append("FOV")
    _, by_obstacle = world.occlusion(q)
    if np.any(np.asarray(by_obstacle)[:, : spec.ntarget]):
        out.append("OCCLUSION")
    if np.any(q < lo) or np.any(q > hi):
        out.append("JOINT_LIMIT")
    if np.any(world.contacts(q)):
        out.append("CONTACT")
    return out


def _run(scene, grader, outliers, estimator="tukey"):
    solved, bad = 0, []
    for seed in SEEDS:
        p = vmrrt.plan(scene, seed=seed, outlier_ratio=outliers, noise_px=0.5, estimator=estimator, settings=SETTINGS)
        if p.solved:
            solved += 1
            v = violations(grader, p)
            if v:
                bad.append((seed, v))
    return solved, bad


@pytest.mark.parametrize("outliers", [0.0, 0.2])
def test_flagship_success_and_ground_truth(scene, grader, outliers):
    solved, bad = _run(scene, grader, outliers)
    print(f"{outliers:.0%} outliers: {solved}/30 solved, {len(bad)} fail the ground-truth re-check {bad}")
    assert not bad, f"paths that fail the ground-truth re-check: {bad}"
    assert solved >= 28, f"{solved}/30 solved at {outliers:.0%} outliers"


def test_flagship_30_percent_robust_versus_least_squares(scene, grader):
    solved, bad = _run(scene, grader, 0.3)
    ls_solved, ls_bad = _run(scene, grader, 0.3, estimator="ls")
    print(f"30% outliers: tukey {solved}/30 solved, {len(bad)} fail the re-check; "
          f"ls {ls_solved}/30 solved, {len(ls_bad)} fail the re-check ({len(ls_bad) / max(ls_solved, 1):.0%})")
    assert not bad, f"robust paths that fail the ground-truth re-check: {bad}"
    assert solved >= 27, f"{solved}/30 solved at 30% outliers"
