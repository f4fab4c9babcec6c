"""The planner statistically (OMPL style): success over seeded flagship problems, and every
returned path re-checked densely against the world's ground truth.

Ground truth per edge, at >= 20 points along the joint-space segment between waypoints: the
noise-free features of every target point inside the image, no target point hidden by the
obstacle in 3D (ray casts), the joint limits, and no arm-environment contact (C MuJoCo).

These are long runs on a CPU (marked ``slow``; still part of the suite).
"""


import pytest

import vmrrt
from vmrrt.world.grade import path_violations

POINTS_PER_EDGE = 20

# Each level's 30 plans are one batched call (``vmrrt.plan_batch``, the session fixture ``flagship_plans``). The thresholds are the issue's:
# >= 28/30 solved at 0 % and 20 %, >= 27/30 at 30 % with Tukey, every path clean under the re-check.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def grader(flagship):
    return vmrrt.World(flagship)


def violations(world, plan) -> list[str]:
    """Ground-truth violations of a plan's path (empty: clean)."""
    return path_violations(world, plan.q, POINTS_PER_EDGE)


def _run(flagship_plans, grader, outliers, estimator="tukey"):
    solved, bad = 0, []
    plans = flagship_plans(outliers, estimator)
    for seed, p in enumerate(plans):
        if p.solved:
            solved += 1
            v = violations(grader, p)
            if v:
                bad.append((seed, v))
    return solved, bad


@pytest.mark.parametrize("outliers", [0.0, 0.2])
def test_flagship_success_and_ground_truth(flagship_plans, grader, outliers):
    solved, bad = _run(flagship_plans, grader, outliers)
    print(f"{outliers:.0%} outliers: {solved}/30 solved, {len(bad)} fail the ground-truth re-check {bad}")
    assert not bad, f"paths that fail the ground-truth re-check: {bad}"
    assert solved >= 28, f"{solved}/30 solved at {outliers:.0%} outliers"


def test_flagship_30_percent_robust_versus_least_squares(flagship_plans, grader):
    solved, bad = _run(flagship_plans, grader, 0.3)
    ls_solved, ls_bad = _run(flagship_plans, grader, 0.3, estimator="ls")
    print(f"30% outliers: tukey {solved}/30 solved, {len(bad)} fail the re-check; "
          f"ls {ls_solved}/30 solved, {len(ls_bad)} fail the re-check ({len(ls_bad) / max(ls_solved, 1):.0%})")
    assert not bad, f"robust paths that fail the ground-truth re-check: {bad}"
    assert solved >= 27, f"{solved}/30 solved at 30% outliers"
    # the robust claim: least squares solves as often but its paths fail the re-check where Tukey's do not
    assert len(ls_bad) > len(bad), f"least squares failed {len(ls_bad)} re-checks, Tukey {len(bad)}"
