"""Trials run: one group of trials (one scene, cell, planner and estimator, several seeds) is one call.

``run_group`` is what every executor calls, in-process, in a spawned worker or as a Ray task. vmrrt's
trials of a group plan in one ``plan_cell`` call: one ``vmrrt.plan_batch`` over the group's seeds on an
accelerator, one plan a call on a CPU (faster there, see ``plan_cell``). A row has exactly the columns
``vmrrt.app.db.RUN_NAMES``. A trial whose planner raises is stored as ``status`` CRASH (or
INVALID_START / INVALID_GOAL for a problem the camera cannot pose) with the error in
``failure_reason``: it fails the same way again, so a resumed sweep does not retry it.

Ground truth of every row: ``correct_solution`` is ``vmrrt.world.grade.path_violations`` of the
path (dense, true features, 3D ray casts, C-MuJoCo contacts) in the noise-free world;
``jacobian_error`` compares the waypoints' target Jacobians with ``World.jacobian``.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from vmrrt.app import simulate
from vmrrt.app.db import RUN_NAMES, Status
from vmrrt.app.provenance import device, git_commit, vmrrt_version
from vmrrt.app.run import run
from vmrrt.app.worlds import resolve_scene, world_for
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.smooth import path_length
from vmrrt.world.grade import path_violations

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


def plan_cell(scene, seeds, *, outlier_ratio: float = 0.0, noise_px: float = 0.0,
              settings: PlannerSettings | None = None) -> list:
    """vmrrt's plans of one cell for several seeds: the one place a sweep calls the planner.

    On an accelerator, one ``vmrrt.plan_batch`` call: the group's seeds plan in one compiled loop (each
    plan's ``plan_time_s`` is the batch's wall time over its plans, and the batch shares one margin). On a
    CPU the seeds plan one a call, in order, as ``vmrrt.plan`` (each with its own time and margin): under
    ``vmap`` every slot pays for the branches of all, and the 2-core CPU planned the OMPL sweep's problems
    at 1.31 and 2.02 s a plan in calls of 8 against 0.86 and 0.89 s one a call
    (``experiments/results/ompl.db``, ``ompl_single.db``).

    Args:
      scene:         a ``Scene`` or a scene path
      seeds:         the trials' seeds                                   (G,)
      outlier_ratio, noise_px: the camera's
      settings:      the cell's ``PlannerSettings`` (estimator and margin included)

    Returns:
      one ``Plan`` per seed, in the order of ``seeds``.
    """
    kw = dict(outlier_ratio=outlier_ratio, noise_px=noise_px, settings=settings)
    if jax.default_backend() == "cpu":
        return [simulate.plan(scene, seed=int(s), **kw) for s in seeds]
    return simulate.plan_batch(scene, seeds=[int(s) for s in seeds], **kw)


def _failed(row: dict, e: Exception) -> None:
    """A trial that raised: an invalid problem (the start or goal not seen) or a planner crash (OMPL's CRASH)."""
    text = str(e)
    if isinstance(e, ValueError):
        status = Status.INVALID_GOAL if text.startswith("goal") else Status.INVALID_START
    else:
        status = Status.CRASH
    row.update(status=int(status), solved=0, failure_reason=f"{type(e).__name__}: {text}")


def _finish(trial, row: dict, scene, truth, wp: dict, plan=None, extra=None, exc=None) -> None:
    """A trial's row from its plan (or its error): ground-truth re-check, then execution when asked."""
    try:
        if exc is not None:
            raise exc
        plan_fields(row, plan, truth, extra)
        if trial.run == "plan+execute" and plan.solved:
            execution_fields(row, run(scene, seed=trial.seed, rollouts=trial.rollouts, plan=plan, **wp))
    except Exception as e:  # noqa: BLE001 - a failed trial is a result, stored with its message
        _failed(row, e)


def run_trial(trial) -> dict:
    """One trial's row (exactly ``RUN_NAMES``), planned alone (``run_group`` batches vmrrt's)."""
    return run_group([trial])[0][1]


def run_group(group) -> list[tuple[str, dict]]:
    """Runs one group of trials (same scene, cell, planner, estimator; several seeds): [(trial id, row), ...].

    The group is the unit of batching: vmrrt's trials plan in one ``plan_cell`` call over the group's
    seeds (if that raises, each trial plans alone so that the error is its own); OMPL's peers and the
    direct baseline run trial by trial. ``wall_time`` is the group's wall time shared out evenly.
    """
    t0 = time.perf_counter()
    t = group[0]
    if any((g.scene, g.params, g.planner, g.estimator) != (t.scene, t.params, t.planner, t.estimator) for g in group):
        raise ValueError("a group holds trials of one scene, cell, planner and estimator")
    scene = resolve_scene(t.scene)
    truth = world_for(scene)  # noise-free: the ground-truth re-checks
    wp = t.world_parameters()
    rows = [empty_row(g) for g in group]
    if t.planner == "vmrrt":
        st = t.planner_settings()
        try:
            plans = [(p, None) for p in plan_cell(scene, [g.seed for g in group], settings=st, **wp)]
        except Exception:  # noqa: BLE001 - find which trial fails, and how
            plans = []
            for g in group:
                try:
                    plans.append((plan_cell(scene, [g.seed], settings=st, **wp)[0], None))
                except Exception as e:  # noqa: BLE001
                    plans.append((None, e))
        for g, row, (plan, exc) in zip(group, rows, plans):
            _finish(g, row, scene, truth, wp, plan=plan, exc=exc)
    elif t.planner == "direct":
        for g, row in zip(group, rows):
            try:
                result = run(scene, seed=g.seed, rollouts=g.rollouts, direct=True, **wp)
                row.update(time=0.0, measurements=int(result.plan_fields["measurements"]),
                           exploratory_motions=int(result.plan_fields["exploratory_motions"]),
                           status=int(Status.UNKNOWN))
                execution_fields(row, result)
            except Exception as e:  # noqa: BLE001
                _failed(row, e)
    else:
        from vmrrt.app.ompl_peer import plan_ompl

        st = t.planner_settings()
        for g, row in zip(group, rows):
            try:
                plan, extra = plan_ompl(scene, g.planner, seed=g.seed, settings=st, time_limit=g.time_limit, **wp)
            except Exception as e:  # noqa: BLE001
                plan, extra, exc = None, None, e
            else:
                exc = None
            _finish(g, row, scene, truth, wp, plan=plan, extra=extra, exc=exc)
    wall = (time.perf_counter() - t0) / len(group)
    for row in rows:
        row["wall_time"] = wall
    return [(g.id, row) for g, row in zip(group, rows)]


__all__ = ["execution_fields", "jacobian_error", "plan_cell", "plan_fields", "run_group", "run_trial"]
