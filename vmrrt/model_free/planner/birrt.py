"""The robust visual-motor BiRRT (RRT-Connect) as a JAX program: ``plan_with`` and ``plan_batch_with``.

A plan is a ``PlannerState`` (``vmrrt.model_free.planner.state``) driven round by round by one
pure, jitted ``round(state, pvec) -> state`` (``vmrrt.model_free.planner.rounds``). Each round
draws ``batch`` samples and, for all of them at once (``vmrrt.model_free.planner.proposals``):

1. a random configuration (uniform in the sampling box, or the other tree's root with
   probability ``goal_bias``, ...) matched to its nearest free memory sample (a data point);
2. the nearest node of the slot's tree in the metric ``|dq|^2 + (w |ds|)^2`` and the
   extension end ``q_near + step * unit(q_rand - q_near)``, matched to its nearest memory
   sample within ``match_radius``; that sample's own reading is labelled by the robust fit of
   its neighbours, an outlier is replaced by its nearest inlier neighbour, or dropped (the first
   ``fit_slots`` matched ends are fitted, further ones are retried the next round);
3. the edge check from the nearest node to the new data point at ``grow_L`` points;
4. for the first ``connect_slots`` extensions that passed, the other tree's connect chain
   (RRT-Connect: extend one tree, connect the other; slots alternate the roles) and the direct
   edge between the two.

The round appends the valid nodes to both trees, and where an extension end has no data nearby
but is predicted free, asks for exploratory orthogonal motions there through the observer; the
next round retries those extensions on the new data. A connected path is re-checked at ``L``
points with path-consistent Jacobians (``vmrrt.model_free.planner.path``) before it is accepted;
a failing edge is cut from its tree with its subtree and the trees grow on.

``plan_with`` runs one plan in device mode (a JAX observer: the whole plan in one compiled
``lax.while_loop``) or host mode (any observer: the same round driven from Python);
``plan_batch_with`` plans many problems in one compiled loop (``vmrrt.model_free.planner.batch``).
The path is then shortcut and smoothed, every returned edge re-checked at ``L``.

References:
  S. M. LaValle, J. J. Kuffner, Randomized kinodynamic planning, IJRR 2001 (RRT-Connect);
  A. Shademan, M. Jägersand, Robust sampling-based planning for vision-based control.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import jax
import numpy as np

from vmrrt.model_free.compile_clock import compile_seconds
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.planner import batch, loop
from vmrrt.model_free.planner.plan import Plan
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.finish import finish_chunk, finish_paths

INIT_CHUNK = 8  # problems per batched call of a batch's initial states
from vmrrt.model_free.planner.state import Stat, Status, reason_name
from vmrrt.types import Spec

def plan_with(observer, spec: Spec, start_y, goal_s, memory: Memory, *, start_q, goal_q,
              settings: PlannerSettings | None = None, seed: int = 0, scene: str = "",
              measurements: int = 0, exploratory_motions: int = 0, mode: str = "auto") -> Plan:
    """Plans from the start ``(start_q, start_y)`` to the goal image ``goal_s`` on raw data, model-free.

    Args:
      observer:    ``(key, q (B, nq)) -> y (B, ny)``: the camera (simulated or real)
      spec:        joint limits, image size and point counts
      start_y:     taught reading at the start, px                        (ny,)
      goal_s:      taught target reading at the goal (s*), px             (ns,)
      memory:      raw samples, e.g. from ``vmrrt.model_free.planner.problem.define`` (copied, never changed)
      start_q:     start joint angles, rad                                (nq,)
      goal_q:      goal joint angles (where s* was taught), rad           (nq,)
      settings:    ``PlannerSettings`` (None: defaults)
      seed:        seeds every random choice (same seed and round/sample budgets: same plan)
      scene:       a name recorded in the plan
      measurements, exploratory_motions: readings already taken (teaching, prefill), for the totals
      mode:        "device" (the whole plan in one compiled loop; a JAX observer), "host" (rounds driven
                   from Python, the observer called between them; any observer, and ``max_time_s``) or
                   "auto" (device when the observer traces and there is no time budget, else host)

    Returns:
      ``Plan`` (``Plan.mode`` says which); unsolved plans carry ``failure_reason``.

    Raises:
      ValueError: shapes that do not match the spec, NaN readings or joint angles, a memory too
        small, a start or goal that is itself invalid (the message names its reasons), or an unknown mode.

    References:
      LaValle & Kuffner (RRT-Connect); Shademan & Jägersand (robust visual-motor planning).
    """
    st = _settings(settings)
    t0 = time.perf_counter()
    c0 = compile_seconds()
    if mode == "auto":
        mode = "device" if st.max_time_s is None and loop.traceable(observer, spec, st) else "host"
    state = loop.initial_state(spec, start_y, goal_s, memory, start_q=start_q, goal_q=goal_q, settings=st, key=_key(seed),
                               measurements=measurements, exploratory_motions=exploratory_motions)
    state, times = loop.run(observer, spec, state, st, mode)
    r = dict(_result(jax.device_get(state), st, times), mode=mode)
    plan = _finish(spec, st, r, _finish_all(spec, st, [r])[0], seed=seed, scene=scene)
    total = time.perf_counter() - t0
    # every kernel compiled while planning (round, checks, smoother); JAX times spans by the wall clock
    compile_s = min(compile_seconds() - c0, total)
    return dataclasses.replace(plan, plan_time_s=total - compile_s, compile_time_s=compile_s)


PROBLEM_KEYS = ("start_y", "goal_s", "memory", "start_q", "goal_q", "seed")


def plan_batch_with(observer, spec: Spec, problems, *, settings: PlannerSettings | None = None,
                    max_slots: int | None = None, shard: bool = True) -> list[Plan]:
    """Plans many problems sharing one observer in one compiled loop (``vmrrt.model_free.planner.batch``).

    Args:
      observer:  a JAX ``(key, q (B, nq)) -> y (B, ny)`` (it runs inside the compiled loop)
      spec:      joint limits, image size and point counts
      problems:  a sequence of dicts of ``plan_with``'s per-problem arguments: ``start_y``, ``goal_s``,
                 ``memory``, ``start_q``, ``goal_q``, ``seed`` (and optionally ``scene``,
                 ``measurements``, ``exploratory_motions``)
      settings:  ``PlannerSettings`` shared by all (None: defaults)
      max_slots: plans in flight at once at most (None: ``batch.default_slots()``; finished slots take waiting
                 problems)
      shard:     spread the slots over the local devices (when there are several and they divide the slots)

    Returns:
      one ``Plan`` per problem, in order; each reports its own rounds and samples, ``plan_time_s``
      the batch's wall time over its number of plans and ``batch_time_s`` the whole.

    Raises:
      ValueError: an observer that is not a JAX function, a problem without one of ``PROBLEM_KEYS``,
        or any of ``plan_with``'s reasons (the message names the problem's index).
    """
    st = _settings(settings)
    problems = list(problems)
    if not problems:
        return []
    if not loop.traceable(observer, spec, st):
        raise ValueError("plan_batch_with needs a JAX observer (it runs inside the compiled loop); plan a camera "
                         "that is not one with plan_with, problem by problem (host mode)")
    t0 = time.perf_counter()
    c0 = compile_seconds()
    for i, pr in enumerate(problems):
        missing = [k for k in PROBLEM_KEYS if k not in pr]
        if missing:
            raise ValueError(f"problem {i} lacks {missing} (a problem holds {PROBLEM_KEYS})")
    states = loop.initial_states(spec, [dict(pr, key=_key(pr["seed"])) for pr in problems], st, chunk=INIT_CHUNK)
    finals, times = batch.run_batch(observer, spec, states, st, max_slots=max_slots, shard=shard)
    per = {n: times[n] / len(problems) for n in ("compile_s", "device_s")}
    results = [dict(_result(f, st, dict(per, explore_s=0.0)), mode="device") for f in finals]
    finished = _finish_all(spec, st, results, chunk=finish_chunk())
    plans = [_finish(spec, st, r, f, seed=pr["seed"], scene=pr.get("scene", "")) for r, f, pr in zip(results, finished, problems)]
    total = time.perf_counter() - t0
    compile_s = min(compile_seconds() - c0, total)
    return [dataclasses.replace(p, plan_time_s=(total - compile_s) / len(plans), compile_time_s=compile_s,
                                batch_time_s=total - compile_s) for p in plans]


def _settings(settings) -> PlannerSettings:
    st = settings or PlannerSettings()
    if not isinstance(st, PlannerSettings):
        raise ValueError(f"settings must be PlannerSettings, got {type(st).__name__}")
    return st


def _key(seed) -> jax.Array:
    """The planner's key of a seed (the problem definition folds in 0, the planner 1)."""
    return jax.random.fold_in(jax.random.key(int(seed)), 1)


def _finish_all(spec: Spec, st: PlannerSettings, results: list[dict], chunk: int = 1) -> list[dict]:
    """The solved results' paths shortcut and smoothed in batched calls of ``chunk`` paths (``finish_paths``)."""
    solved = [r for r in results if r["path"] is not None]
    done = iter(finish_paths(spec, st, [r["path"][:3] for r in solved], chunk=chunk))
    return [next(done) if r["path"] is not None else None for r in results]


def _finish(spec: Spec, st: PlannerSettings, r: dict, finished: dict | None, *, seed, scene: str) -> Plan:
    """The ``Plan`` of a raw result and its finished path (``finish_paths``; None when unsolved)."""
    trees = r["trees"]
    q = np.zeros((0, spec.nq), np.float32)
    y = np.zeros((0, spec.ny), np.float32)
    J = np.zeros((0, spec.ny, spec.nq), np.float32)
    fov = occ = np.zeros(0, np.float32)
    raw = 0
    swapped = np.zeros(0, bool)
    if finished is not None:
        raw, swapped = len(r["path"][0]), r["path"][3]  # path-consistent Jacobians, every edge re-checked at L
        q, y, J = finished["q"], finished["y"], finished["J"]
        fov, occ = finished["fov_margin"].astype(np.float32), finished["occlusion_margin"].astype(np.float32)
    label = r["label"]
    stats = r["stats"]
    return Plan(
        q=q, s=y[:, : spec.ns], o=y[:, spec.ns:], J=J, solved=r["path_nodes"] is not None,
        failure_reason="" if r["path_nodes"] is not None else _failure(r), scene=scene, seed=int(seed),
        edge_fov_margin=fov, edge_occlusion_margin=occ, rounds=r["rounds"], samples=r["samples"],
        tree_sizes=np.array([len(t["q"]) for t in trees], np.int64), raw_waypoints=raw, mode=r["mode"],
        measurements=int(stats["measurements"]), exploratory_motions=int(stats["exploratory_motions"]),
        outliers_detected=int(np.sum(label == 2)), outlier_q=np.asarray(r["outlier_q"], np.float32),
        outliers_replaced=int(stats["outliers_replaced"]),
        outliers_dropped=int(stats["outliers_dropped"]), jacobians_replaced=int(swapped.sum()),
        device_time_s=r["device_s"], explore_time_s=r["explore_s"],
        trees={"start": trees[0], "goal": trees[1]}, settings=dataclasses.asdict(st),
    )


def _result(s, st: PlannerSettings, times: dict) -> dict:
    """The final ``PlannerState`` (fetched) as the raw result ``plan_with`` post-processes."""
    status = Status(int(s.status))
    trees = []
    for w in range(2):
        n = int(s.tn[w])
        trees.append(dict(q=s.tq[w, :n], y=s.ty[w, :n], J=s.tJ[w, :n], inlier=np.ones(n, bool), parent=s.parent[w, :n],
                          row=s.row[w, :n].astype(np.int64), alive=s.alive[w, :n]))
    K = int(s.path_n)
    path = (s.path_q[:K], s.path_y[:K], s.path_J[:K], s.path_swapped[:K]) if status == Status.SOLVED else None
    reasons = collections.Counter({reason_name(i): int(c) for i, c in enumerate(s.reasons) if c})
    stats = {n.name.lower(): int(s.stats[n]) for n in Stat}
    return dict(trees=trees, path_nodes=K if path is not None else None, path=path,
                failure=None if path is not None else status.describe(st), reasons=reasons, stats=stats,
                rounds=int(s.rounds), samples=int(s.samples), label=s.label[: int(s.count)],
                outlier_q=s.mq[: int(s.count)][s.label[: int(s.count)] == 2], **times)


def _failure(r) -> str:
    top = ", ".join(f"{k} {v}" for k, v in r["reasons"].most_common(3))
    sizes = "+".join(str(len(t["q"])) for t in r["trees"])
    return f"{r['failure']}: the trees ({sizes} nodes) did not connect; most frequent rejections: {top or 'none'}"


__all__ = ["plan_with", "plan_batch_with", "PROBLEM_KEYS"]
