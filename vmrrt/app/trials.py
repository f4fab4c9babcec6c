"""Trials run: one group of trials (one scene, cell, planner and estimator, several seeds) is one call.

``run_group`` is what every executor calls, in-process, in a spawned worker or as a Ray task. It loops
over ``vmrrt.plan`` / ``vmrrt.run`` today; a batched planner (``plan_batch``) can take its place
inside without changing a row. A row has exactly the columns ``vmrrt.app.db.RUN_NAMES``. A trial
whose planner raises is stored as ``status`` CRASH with the error in ``failure_reason`` (it fails
the same way again, so a resumed sweep does not retry it).

Ground truth of every row: ``correct_solution`` is ``vmrrt.world.grade.path_violations`` of the
path (dense, true features, 3D ray casts, C-MuJoCo contacts) in the noise-free world;
``jacobian_error`` compares the waypoints' target Jacobians with ``World.jacobian``.
"""

from __future__ import annotations

import time

import numpy as np

from vmrrt.app import simulate
from vmrrt.app.db import RUN_NAMES, Status
from vmrrt.app.provenance import device, git_commit, vmrrt_version
from vmrrt.app.run import run
from vmrrt.app.worlds import resolve_scene, world_for
from vmrrt.model_free.planner.smooth import path_length
from vmrrt.world.grade import Outcome, path_violations

def jacobian_error(world, q: np.ndarray, J: np.ndarray) -> float | None:
    """Median over waypoints of ‖Ĵ_s − J_s‖_F / ‖J_s‖_F on the target rows (``World.jacobian``), None for no path.

    Args:
      world: the noise-free ``World`` of the scene
      q:     waypoints, rad                                             (K, nq)
      J:     their Jacobian estimates                                   (K, ny, nq)
    """
    if len(q) == 0:
        return None
    ns = world.spec.ns
    true = np.asarray(world.jacobian(np.asarray(q, np.float32)), np.float64)[:, :ns]
    est = np.asarray(J, np.float64)[:, :ns]
    err = np.linalg.norm(est - true, axis=(1, 2)) / np.linalg.norm(true, axis=(1, 2))
    return float(np.median(err))


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def empty_row(trial) -> dict:
    row = dict.fromkeys(RUN_NAMES)
    row.update(seed=trial.seed, device=device(), vmrrt_version=vmrrt_version(), git_commit=git_commit(), executed=0)
    return row


def plan_fields(row: dict, plan, world, extra: dict | None = None) -> None:
    """Fills the plan columns of ``row`` from a ``Plan`` (vmrrt's or an OMPL peer's)."""
    solved = bool(plan.solved)
    row.update(time=float(plan.plan_time_s), solved=int(solved), compile_time=float(plan.compile_time_s),
               measurements=int(plan.measurements), exploratory_motions=int(plan.exploratory_motions),
               outliers_detected=int(plan.outliers_detected), iterations=int(plan.rounds) or None,
               graph_states=int(np.sum(plan.tree_sizes)), failure_reason=None if solved else plan.failure_reason,
               status=int(Status.EXACT_SOLUTION if solved else Status.TIMEOUT))
    if solved:
        q = np.asarray(plan.q)
        bad = path_violations(world, q)
        row.update(solution_length=path_length(q), solution_segments=max(len(q) - 1, 0), correct_solution=int(not bad),
                   gt_violations=",".join(bad), gt_violation_count=len(bad), jacobian_error=jacobian_error(world, q, plan.J),
                   min_fov_margin_px=_num(plan.min_fov_margin_px), min_occlusion_margin_px=_num(plan.min_occlusion_margin_px))
    row.update(extra or {})


def execution_fields(row: dict, result) -> None:
    """Fills the execution columns from a ``RunResult``."""
    d = result.as_dict()
    row.update(executed=int(d["executed"]))
    if result.grades is None:
        return
    row.update(execution_success=float(d["success_rate"]), outcome=int(result.grades.outcome[0]),
               final_error_px=d["final_error_px"], min_true_occlusion_margin_px=d["min_true_occlusion_margin_px"],
               min_true_fov_margin_px=d["min_true_fov_margin_px"], occlusion_events=int(d["occlusion_events"]),
               joint_limit_violations=int(d["joint_limit_violations"]))


def run_trial(trial) -> dict:
    """One trial's row (exactly ``RUN_NAMES``)."""
    t0 = time.perf_counter()
    row = empty_row(trial)
    scene = resolve_scene(trial.scene)
    truth = world_for(scene)  # noise-free: the ground-truth re-checks
    wp = trial.world_parameters()
    try:
        if trial.planner == "direct":
            result = run(scene, seed=trial.seed, rollouts=trial.rollouts, direct=True, **wp)
            row.update(time=0.0, measurements=int(result.plan_fields["measurements"]),
                       exploratory_motions=int(result.plan_fields["exploratory_motions"]), status=int(Status.UNKNOWN))
            execution_fields(row, result)
        else:
            st = trial.planner_settings()
            if trial.planner == "vmrrt":
                plan, extra = simulate.plan(scene, seed=trial.seed, settings=st, **wp), {}
            else:
                from vmrrt.app.ompl_peer import plan_ompl

                plan, extra = plan_ompl(scene, trial.planner, seed=trial.seed, settings=st,
                                        time_limit=trial.time_limit, **wp)
            plan_fields(row, plan, truth, extra)
            if trial.run == "plan+execute" and plan.solved:
                execution_fields(row, run(scene, seed=trial.seed, rollouts=trial.rollouts, plan=plan, **wp))
    except ValueError as e:  # an invalid problem: the start or goal is not seen, a bad shape
        text = str(e)
        row.update(status=int(Status.INVALID_GOAL if text.startswith("goal") else Status.INVALID_START),
                   solved=0, failure_reason=f"{type(e).__name__}: {text}")
    except Exception as e:  # noqa: BLE001 - a planner crash is a result (OMPL's CRASH), stored with its message
        row.update(status=int(Status.CRASH), solved=0, failure_reason=f"{type(e).__name__}: {e}")
    row["wall_time"] = time.perf_counter() - t0
    return row


def run_group(group) -> list[tuple[str, dict]]:
    """Runs one group of trials (same scene, cell, planner, estimator; several seeds): [(trial id, row), ...].

    The group is the unit of batching: today a loop over ``run_trial``; with a batched planner, one
    ``plan_batch`` call over the group's seeds, giving the same rows.
    """
    return [(t.id, run_trial(t)) for t in group]


__all__ = ["execution_fields", "jacobian_error", "plan_fields", "run_group", "run_trial"]
