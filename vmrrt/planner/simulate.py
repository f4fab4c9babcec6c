"""``vmrrt.plan``: plan on a simulated scene (world glue, not a planning module).

This is the one planner-side file that touches the world: it builds a ``World`` for the
scene, hands only its ``observer()`` and the model-free ``spec`` to the problem definition and
to ``plan_with``. The planning modules (settings, tree, birrt, problem, shortcut, plan) never
import the world, the scene loader or MuJoCo.
"""

from __future__ import annotations

import os

import jax

from vmrrt.planner.birrt import plan_with
from vmrrt.planner.plan import Plan
from vmrrt.planner.problem import define
from vmrrt.planner.settings import PlannerSettings

_WORLDS: dict = {}  # (scene path, noise, outliers) -> World: repeated calls reuse its compiled camera


def plan(scene, *, seed: int = 0, outlier_ratio: float = 0.0, noise_px: float = 0.0, estimator: str = "tukey",
         margin_px: float | None = None, settings: PlannerSettings | None = None) -> Plan:
    """Teach start and goal, explore, and plan on a simulated scene.

    Args:
      scene:         a ``Scene`` or the path of a scene file
      seed:          seeds teaching, exploration, the camera's noise and the planner
      outlier_ratio: fraction of corrupted measurements
      noise_px:      Gaussian pixel noise
      estimator:     "tukey", "huber" or "ls" (overrides ``settings.estimator``)
      margin_px:     pixel safety margin (None: ``settings.margin_px``, 10 px by default)
      settings:      ``PlannerSettings``

    Returns:
      ``Plan`` (``Plan.as_dict()`` is the CLI's JSON object).
    """
    from vmrrt.scene import Scene, load_scene
    from vmrrt.world import World

    if not isinstance(scene, Scene):
        scene = load_scene(os.fspath(scene))
    st = settings or PlannerSettings()
    st = st.replace(estimator=estimator)
    if margin_px is not None:
        st = st.replace(margin_px=float(margin_px))
    key = (os.path.abspath(scene.path), float(noise_px), float(outlier_ratio))
    world = _WORLDS.get(key)
    if world is None or world.scene is not scene and world.scene.path != scene.path:
        world = World(scene, noise_px=noise_px, outlier_ratio=outlier_ratio)
        _WORLDS[key] = world
    observer = world.observer()
    k_problem = jax.random.fold_in(jax.random.key(int(seed)), 0)  # plan_with folds in 1
    problem = define(k_problem, observer, scene.spec, scene.start_q, scene.goal_q, st)
    return plan_with(observer, scene.spec, problem.start_y, problem.goal_s, problem.memory, start_q=problem.start_q,
                     goal_q=problem.goal_q, settings=st, seed=seed, scene=scene.name,
                     measurements=problem.measurements, exploratory_motions=problem.exploratory_motions)


__all__ = ["plan"]
