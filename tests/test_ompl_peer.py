"""OMPL as a peer: RRTConnect with ground-truth validity (ompl-oracle) and with vmrrt's model-free
validity (ompl-rrtconnect) solve the flagship; the oracle's path passes the dense ground-truth
re-check, the model-free peer's path is re-checked and its violations reported (a row's fields)."""

import numpy as np
import pytest

from vmrrt.app.ompl_peer import plan_ompl
from vmrrt.app.trials import plan_fields, empty_row
from vmrrt.app.sweep import Trial
from vmrrt.app.worlds import world_for
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.world.grade import path_violations

SEED = 0


def _trial(planner):
    return Trial("t", "", "wam_occlusion", planner, "-", (), SEED, "plan", (), 1, 120.0)


@pytest.mark.parametrize("planner, rounds", [("ompl-oracle", 20), ("ompl-rrtconnect", 60)])
def test_peer_solves_the_flagship_and_is_rechecked(flagship, planner, rounds):
    st = PlannerSettings(max_rounds=rounds)
    plan, extra = plan_ompl(flagship, planner, seed=SEED, settings=st, time_limit=120.0)
    assert plan.solved, plan.failure_reason
    q = np.asarray(plan.q)
    assert np.allclose(q[0], flagship.start_q, atol=1e-6) and np.allclose(q[-1], flagship.goal_q, atol=1e-6)
    assert np.all(np.linalg.norm(np.diff(q, axis=0), axis=1) <= st.step + 1e-6)  # servo-sized steps
    assert plan.s.shape == (len(q), flagship.spec.ns) and plan.J.shape == (len(q), flagship.spec.ny, flagship.spec.nq)
    assert np.all(np.isfinite(plan.s))
    assert extra["status"] == 6 and extra["collision_checks"] > 0
    truth = world_for(flagship)
    bad = path_violations(truth, q)
    row = empty_row(_trial(planner))
    plan_fields(row, plan, truth, extra)
    assert row["solved"] == 1 and row["gt_violations"] == ",".join(bad) and row["gt_violation_count"] == len(bad)
    assert row["correct_solution"] == int(not bad)
    if planner == "ompl-oracle":
        assert bad == []  # ground truth checked while planning: the dense re-check agrees
        assert row["jacobian_error"] < 1e-3  # the oracle's waypoints carry the true Jacobian
    else:
        assert set(bad) <= {"FOV", "OCCLUSION", "JOINT_LIMIT", "CONTACT"}
        assert row["measurements"] > 0 and 0 < row["jacobian_error"] < 1.0


def test_same_seed_same_path(flagship):
    st = PlannerSettings(max_rounds=20)
    a, ea = plan_ompl(flagship, "ompl-oracle", seed=3, settings=st)
    b, eb = plan_ompl(flagship, "ompl-oracle", seed=3, settings=st)
    assert ea["collision_checks"] == eb["collision_checks"] and np.array_equal(a.q, b.q)
