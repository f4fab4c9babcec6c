"""``vmrrt.plan``: plan on a simulated scene, the glue between the two sides.

It takes the scene's ``World`` (``vmrrt.app.worlds.world_for``) and hands only its ``observer()`` and
the model-free ``spec`` to the problem definition and to ``plan_with``.
"""

from __future__ import annotations

import jax

from vmrrt.app.worlds import resolve_scene, world_for
from vmrrt.model_free.planner.birrt import plan_with
from vmrrt.model_free.planner.plan import Plan
from vmrrt.model_free.planner.problem import define
from vmrrt.model_free.planner.settings import PlannerSettings


def plan(scene, *, seed: int = 0, outlier_ratio: float = 0.0, noise_px: float = 0.0, estimator: str | None = None,
         margin_px: float | None = None, settings: PlannerSettings | None = None) -> Plan:
    """Teach start and goal, explore, and plan on a simulated scene.

    Args:
      scene:         a ``Scene`` or the path of a scene file
      seed:          seeds teaching, exploration, the camera's noise and the planner
      outlier_ratio: fraction of corrupted measurements
      noise_px:      Gaussian pixel noise
      estimator:     "tukey", "huber" or "ls"; None: ``settings.estimator`` ("tukey" by default).
                     Given, it replaces ``settings.estimator``.
      margin_px:     pixel safety margin; None: ``settings.margin_px`` (10 px by default). Given, it
                     replaces ``settings.margin_px``.
      settings:      ``PlannerSettings``

    Returns:
      ``Plan`` (``Plan.as_dict()`` is the CLI's JSON object).
    """
    sc = resolve_scene(scene)
    st = settings or PlannerSettings()
    if not isinstance(st, PlannerSettings):
        raise ValueError(f"settings must be PlannerSettings, got {type(st).__name__}")
    if estimator is not None:
        st = st.replace(estimator=estimator)
    if margin_px is not None:
        st = st.replace(margin_px=float(margin_px))
    observer = world_for(sc, noise_px, outlier_ratio).observer()
    k_problem = jax.random.fold_in(jax.random.key(int(seed)), 0)  # plan_with folds in 1
    problem = define(k_problem, observer, sc.spec, sc.start_q, sc.goal_q, st)
    return plan_with(observer, sc.spec, problem.start_y, problem.goal_s, problem.memory, start_q=problem.start_q,
                     goal_q=problem.goal_q, settings=st, seed=seed, scene=sc.name,
                     measurements=problem.measurements, exploratory_motions=problem.exploratory_motions)


__all__ = ["plan"]
