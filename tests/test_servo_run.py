"""vmrrt.run: the JSON contract, plan execution (stand-in and planner plans), the direct baseline, bad input."""

from __future__ import annotations

import collections
import dataclasses
import os

import jax.numpy as jnp
import numpy as np
import pytest

import vmrrt
from vmrrt.world.grade import Outcome
from vmrrt.app.run import DEFAULT_HORIZON, EXECUTION_FIELDS, PLAN_FIELDS, execute_plans, horizon_for, run
from vmrrt.world.scenegen import check_flagship

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
NOISE, OUTLIERS = 0.5, 0.2
PER_SEGMENT = 8  # joint-space interpolation of the clear path: image waypoints close enough for straight image motion


@dataclasses.dataclass(frozen=True)
class StandInPlan:
    """A hand-made plan in the planner's shape: the flagship's clear joint path, features and Jacobians from the world."""

    q: np.ndarray
    s: np.ndarray
    o: np.ndarray
    J: np.ndarray
    solved: bool = True

    def as_dict(self) -> dict:
        return dict(scene="wam_occlusion", seed=0, solved=True, plan_time_s=0.0, waypoints=len(self.q),
                    path_q=self.q.tolist(), path_s=self.s.tolist(), min_fov_margin_px=None, min_occlusion_margin_px=None,
                    measurements=0, outliers_detected=0, exploratory_motions=0, failure_reason=None)


@pytest.fixture(scope="module")
def stand_in():
    scene = vmrrt.load_scene(FLAGSHIP)
    path = check_flagship(scene).clear_path
    q = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        q.extend(a + (b - a) * t for t in np.linspace(0, 1, PER_SEGMENT + 1)[1:])
    q = np.asarray(q, np.float32)
    world = vmrrt.World(scene)
    y, J = np.asarray(world.features(jnp.asarray(q))), np.asarray(world.jacobian(jnp.asarray(q)))
    ns = scene.spec.ns
    return StandInPlan(q=q, s=y[:, :ns], o=y[:, ns:], J=J)


@pytest.fixture(scope="module")
def planned(stand_in):
    return run(FLAGSHIP, seed=0, rollouts=30, noise_px=NOISE, outlier_ratio=OUTLIERS, plan=stand_in)


def test_as_dict_has_exactly_the_contract(planned):
    d = planned.as_dict()
    assert list(d) == list(PLAN_FIELDS) + list(EXECUTION_FIELDS)
    assert d["executed"] == 30 and 0.0 <= d["success_rate"] <= 1.0
    assert set(d["failure_reasons"]) <= {o.name for o in Outcome if o != Outcome.SUCCESS}
    import json
    json.dumps(d, allow_nan=False)  # plain JSON: no NaN or inf


def test_stand_in_plan_executes_on_flagship(planned):
    g = planned.grades
    assert g.success.sum() >= 28, planned.as_dict()
    tr = planned.trajectories
    assert tr.q.shape[0] == 30 and np.all(np.isfinite(tr.q))
    assert planned.as_dict()["occlusion_events"] <= 2


def test_direct_fields_and_trajectories():
    res = run(FLAGSHIP, seed=0, rollouts=30, noise_px=NOISE, outlier_ratio=OUTLIERS, direct=True)
    assert res.horizon == DEFAULT_HORIZON  # no plan: the default horizon
    d = res.as_dict()
    assert d["solved"] is None and d["waypoints"] == 0 and d["path_q"] == [] and d["executed"] == 30
    assert d["failure_reasons"].get("OCCLUSION", 0) >= 27
    tr = res.trajectories
    assert np.all(tr.first_occluded[res.grades.outcome == Outcome.OCCLUSION] >= 0)
    T = DEFAULT_HORIZON
    assert tr.s_measured.shape == (30, T, 8) and tr.s_true.shape == (30, T + 1, 8)


@pytest.mark.slow
def test_planned_execution_succeeds_on_flagship(flagship_plans):
    """Flagship, seeds 0-29, 20 % outliers, 0.5 px noise: plan with seed s (one batch), execute it with rollout
    seed s (one batched rollout call)."""
    plans = flagship_plans(OUTLIERS)
    solved = [p for p in plans if p.solved]
    g, _ = execute_plans(FLAGSHIP, solved, seeds=[p.seed for p in solved], noise_px=NOISE, outlier_ratio=OUTLIERS)
    outcomes = [Outcome(int(o)).name for o in g.outcome] + ["UNSOLVED"] * (len(plans) - len(solved))
    print(f"planned execution, 20 % outliers: {outcomes.count('SUCCESS')}/30 succeed", collections.Counter(outcomes))
    assert outcomes.count("SUCCESS") >= 28, outcomes


def test_planned_execution_holds_under_a_noisy_camera():
    """Flagship, 20 % outliers, 2 px noise, seeds 0-29: plan with seed s (margin from the measured noise, goal image
    re-read as often as that noise asks), execute it with rollout seed s, all 30 in one batched call: >= 27 succeed
    and none lets the box hide the target (30 of 30 on this CPU)."""
    noise = 2.0
    plans = [vmrrt.plan(FLAGSHIP, seed=s, noise_px=noise, outlier_ratio=OUTLIERS) for s in range(30)]
    solved = [p for p in plans if p.solved]
    assert all(p.settings["margin_px"] >= 12.0 for p in plans), [round(p.settings["margin_px"], 1) for p in plans]
    g, _ = execute_plans(FLAGSHIP, solved, seeds=[p.seed for p in solved], noise_px=noise, outlier_ratio=OUTLIERS)
    outcomes = collections.Counter(Outcome(int(o)).name for o in g.outcome)
    assert int(g.success.sum()) >= 27, (len(solved), outcomes)
    assert outcomes["OCCLUSION"] == 0, outcomes


def test_the_horizon_follows_the_plans_length(planned):
    # 600 steps per 16 waypoints of the padded plan: a long plan under a noisy camera is not cut off by a fixed budget
    assert [horizon_for(k) for k in (1, 16, 17, 32, 33, 64)] == [600, 600, 1200, 1200, 2400, 2400]
    assert planned.horizon == horizon_for(len(planned.plan.q)) and len(planned.plan.q) > 16


def test_bad_input():
    for bad_horizon in (0, -5, 2.5, True, "600"):
        with pytest.raises(ValueError, match="horizon"):
            run(FLAGSHIP, direct=True, horizon=bad_horizon)
    with pytest.raises(ValueError, match="rollouts"):
        run(FLAGSHIP, rollouts=0, direct=True)
    with pytest.raises(ValueError, match="direct"):
        run(FLAGSHIP, direct=True, plan=object())
    with pytest.raises(ValueError, match="Plan"):
        run(FLAGSHIP, plan=object())
    bad = StandInPlan(q=np.zeros((2, 4), np.float32), s=np.full((2, 8), np.nan, np.float32), o=np.zeros((2, 16)),
                      J=np.zeros((2, 24, 4), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        run(FLAGSHIP, plan=bad)
    with pytest.raises(ValueError, match="noise_px"):
        run(FLAGSHIP, noise_px=-1.0, direct=True)
