"""``vmrrt.plan``: plan on a simulated scene, the glue between the two sides.

It takes the scene's ``World`` (``vmrrt.app.worlds.world_for``) and hands only its ``observer()`` and
the model-free ``spec`` to the problem definition and to ``plan_with``. Between the two, the safety
margin follows the data (``vmrrt.model_free.margin``): the camera's noise is measured on the teaching
readings and the margin grows with it (``settings.margin_px`` is the floor).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from vmrrt.app.worlds import observer_for, resolve_scene, world_for
from vmrrt.model_free.margin import margin_for, repeat_noise
from vmrrt.model_free.planner.birrt import plan_batch_with, plan_with
from vmrrt.model_free.planner.plan import Plan
from vmrrt.model_free.planner.problem import define
from vmrrt.model_free.planner.settings import PlannerSettings


def _settings(settings, estimator, margin_px) -> PlannerSettings:
    st = settings or PlannerSettings()
    if not isinstance(st, PlannerSettings):
        raise ValueError(f"settings must be PlannerSettings, got {type(st).__name__}")
    if estimator is not None:
        st = st.replace(estimator=estimator)
    if margin_px is not None:
        st = st.replace(margin_px=float(margin_px))
    return st


def measured_noise(problem: dict) -> float:
    """The camera's noise σ̂ (px) measured on a problem's repeated teaching readings (NaN: none repeated)."""
    m = problem["memory"]
    n = int(m.count)
    return repeat_noise(np.asarray(m.q)[:n], np.asarray(m.y)[:n])


def _with_margin(st: PlannerSettings, margin_px, sigma: float) -> PlannerSettings:
    """``st`` with the margin given, or the one the measured noise asks for (``settings.margin_px`` the floor)."""
    return st.replace(margin_px=float(margin_px) if margin_px is not None else margin_for(sigma, st.margin_px))


def _noted(plan: Plan, sigma: float) -> Plan:
    return dataclasses.replace(plan, settings={**plan.settings, "measured_noise_px": float(sigma) if np.isfinite(sigma) else None})


def plan_problem(scene, observer, seed: int, st: PlannerSettings) -> dict:
    """``plan_with``'s per-problem arguments for a seed on a scene: start and goal taught, the memory pre-filled
    through ``observer``."""
    sc = resolve_scene(scene)
    k_problem = jax.random.fold_in(jax.random.key(int(seed)), 0)  # plan_with folds in 1
    pr = define(k_problem, observer, sc.spec, sc.start_q, sc.goal_q, st)
    return dict(start_y=pr.start_y, goal_s=pr.goal_s, memory=pr.memory, start_q=pr.start_q, goal_q=pr.goal_q,
                seed=int(seed), scene=sc.name, measurements=pr.measurements, exploratory_motions=pr.exploratory_motions)


def plan(scene, *, seed: int = 0, outlier_ratio: float = 0.0, noise_px: float = 0.0, estimator: str | None = None,
         margin_px: float | None = None, settings: PlannerSettings | None = None, camera: str = "simulated") -> Plan:
    """Teach start and goal, explore, and plan on a simulated scene.

    Args:
      scene:         a ``Scene`` or the path of a scene file
      seed:          seeds teaching, exploration, the camera's noise and the planner
      outlier_ratio: fraction of corrupted measurements
      noise_px:      Gaussian pixel noise
      estimator:     "tukey", "huber" or "ls"; None: ``settings.estimator`` ("tukey" by default).
                     Given, it replaces ``settings.estimator``.
      margin_px:     pixel safety margin, used as given; None: ``margin_for(σ̂, settings.margin_px)``, at least
                     ``settings.margin_px`` (10 px by default) and ``7 σ̂`` where the measured noise σ̂ is larger
      settings:      ``PlannerSettings``
      camera:        "simulated" (the world's measurement model) or "rendered" (rendered images and a
                     marker tracker, ``vmrrt.world.rendered``; no noise_px or outlier_ratio then)

    Returns:
      ``Plan`` (``Plan.as_dict()`` is the CLI's JSON object); ``plan.settings["margin_px"]`` is the margin
      used and ``plan.settings["measured_noise_px"]`` the noise σ̂ measured on the teaching readings (px).
    """
    sc = resolve_scene(scene)
    st = _settings(settings, estimator, None)
    observer = observer_for(sc, camera, noise_px, outlier_ratio)
    pr = plan_problem(sc, observer, seed, st)
    sigma = measured_noise(pr)
    st = _with_margin(st, margin_px, sigma)
    return _noted(plan_with(observer, sc.spec, pr.pop("start_y"), pr.pop("goal_s"), pr.pop("memory"), settings=st, **pr),
                  sigma)


def plan_batch(scene, *, seeds, outlier_ratio: float = 0.0, noise_px: float = 0.0, estimator: str | None = None,
               margin_px: float | None = None, settings: PlannerSettings | None = None,
               max_slots: int | None = None) -> list[Plan]:
    """``plan`` for many seeds in one batch (``vmrrt.plan_batch_with``): one ``Plan`` per seed, in order.

    Each seed is taught, explored and planned as ``plan`` does it, with two differences. The batch shares one
    margin: the one the median of its problems' measured noise asks for (the problems share one camera). And
    its slots' rounds run vectorised (``batch.run_batch``), so floating-point sums may round differently
    than in a single plan or a batch of another slot count; the planner, sensitive to its samples, then grows
    other trees and finds another valid path (16 flagship seeds at 20 % outliers: the same 16 solved with 8
    slots and with 2, with other round counts). The same batch (problems, settings, slots, device) repeats
    itself bit for bit. Timing fields: ``plan_time_s`` the batch's wall time over its plans, ``batch_time_s``
    the whole. ``max_slots``: plans in flight at once (None: ``batch.default_slots()``, one on a CPU).
    """
    sc = resolve_scene(scene)
    st = _settings(settings, estimator, None)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("plan_batch needs at least one seed")
    observer = world_for(sc, noise_px, outlier_ratio).observer()
    problems = [plan_problem(sc, observer, s, st) for s in seeds]
    sigmas = np.array([measured_noise(p) for p in problems])
    sigma = float(np.median(sigmas[np.isfinite(sigmas)])) if np.isfinite(sigmas).any() else float("nan")
    st = _with_margin(st, margin_px, sigma)
    return [_noted(p, s) for p, s in zip(plan_batch_with(observer, sc.spec, problems, settings=st, max_slots=max_slots),
                                                   sigmas)]


__all__ = ["plan", "plan_batch", "plan_problem"]
