"""Problem definition: an observer, the model-free spec, start and goal taught by showing, a memory.

Teaching by showing: the robot is put at a keyframe and the camera's readings there are
taken ``teach_readings`` times; the taught reading is their consensus (``teach_consensus``: robust to
outlier readings; a point is missing when most readings miss it). Where the noise measured on those
readings (``vmrrt.model_free.margin.repeat_noise``) asks for more readings to teach a precise image
(``settings.teach_precision_px``), start and goal are read again and refined (``teach_refined``; the
extra readings are counted, not kept in the memory: hundreds of samples at one configuration would
fill every neighbourhood there). The memory is pre-filled
by exploratory orthogonal motions (``vmrrt.model_free.explore``) around centres spread about the
start-goal segment in joint space. Every reading is counted as a measurement.

Nothing here sees a model: only ``observer(key, q) -> y``.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from vmrrt.model_free.explore import motions
from vmrrt.model_free.margin import repeat_noise
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.teach import readings_for, teach_consensus, teach_refined
from vmrrt.types import Observer, Spec



@dataclasses.dataclass(frozen=True)
class Problem:
    """What ``plan_with`` needs (OMPL's problem definition, without a model).

    Attributes:
      observer:            ``(key, q (B, nq)) -> y (B, ny)``
      spec:                joint limits, image size, point counts
      start_q, goal_q:     keyframe joint angles, rad                  (nq,)
      start_y:             taught reading at the start, px              (ny,)
      goal_s:              taught target reading at the goal, px        (ns,)
      memory:              raw samples (teaching readings + exploration)
      measurements:        readings taken so far
      exploratory_motions: readings taken by exploratory motions
    """

    observer: Observer
    spec: Spec
    start_q: np.ndarray
    goal_q: np.ndarray
    start_y: np.ndarray
    goal_s: np.ndarray
    memory: Memory
    measurements: int
    exploratory_motions: int


def measure_motions(key: jax.Array, observer: Observer, centres, delta: float, limits) -> tuple[np.ndarray, np.ndarray]:
    """The configurations and readings of ``vmrrt.model_free.explore.explore`` (bit for bit), without its Jacobian.

    The planner keeps only the raw samples, so the motions (``vmrrt.model_free.explore.motions`` on a numpy
    float32 array) are made on the host and the camera is called once.

    Args:
      key:      PRNG key, passed to the observer
      observer: ``(key, q (N, nq)) -> y (N, ny)``
      centres:  exploration centres, rad                                 (B, nq)
      delta:    motion along each joint, rad
      limits:   (q_low (nq,), q_high (nq,)), rad

    Returns:
      configurations, centre then +e_0, -e_0, +e_1 ... per centre       (B * (2 nq + 1), nq)
      and their readings as delivered                                   (B * (2 nq + 1), ny)
    """
    c = np.asarray(centres, np.float32)
    q = motions(c, delta, limits).reshape(-1, c.shape[1])
    return q, np.asarray(observer(key, q), np.float32)


NEAR_STD = 0.04  # rad; std of the prefill centres placed around the roots


def prefill_centres(key: jax.Array, start_q, goal_q, n: int, spread: float, limits) -> np.ndarray:
    """Start, goal, 8 centres close around them (std ``NEAR_STD``), the rest about the start-goal segment
    (Gaussian, std ``spread``): (n, nq)."""
    start_q, goal_q = np.asarray(start_q, np.float32), np.asarray(goal_q, np.float32)
    k_t, k_n = jax.random.split(key)
    m = max(n - 2, 0)
    t = np.asarray(jax.random.uniform(k_t, (m, 1)))
    noise = np.asarray(jax.random.normal(k_n, (m, start_q.shape[0]))) * spread
    c = start_q + t * (goal_q - start_q) + noise
    lo, hi = limits
    c = np.clip(c, lo, hi)
    # the first centres sit close around start and goal: the roots' Jacobians need
    # neighbours beyond one exploration's 2 readings per joint to be robust to outliers
    near = min(m, 8)
    ends = np.where((np.arange(near) % 2 == 0)[:, None], start_q, goal_q)
    c[:near] = np.clip(ends + noise[:near] * (NEAR_STD / max(spread, 1e-9)), lo, hi)
    return np.concatenate([start_q[None], goal_q[None], c])[:n].astype(np.float32)


def define(key: jax.Array, observer: Observer, spec: Spec, start_q, goal_q,
           settings: PlannerSettings | None = None) -> Problem:
    """Teaches start and goal by showing and pre-fills a memory by exploration through ``observer``.

    Raises ValueError when a keyframe has a shape other than (nq,), is not finite, when the
    camera does not see every target point at the start or the goal, or when teaching and the
    prefill would take more readings than ``settings.max_measurements`` (checked before the prefill).
    """
    st = settings or PlannerSettings()
    for name, q in (("start_q", start_q), ("goal_q", goal_q)):
        a = np.asarray(q)
        if a.shape != (spec.nq,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be {spec.nq} finite joint angles, got {a.tolist()}")
    k_teach, k_centres, k_explore = jax.random.split(key, 3)
    ends = np.stack([start_q, goal_q]).astype(np.float32)
    batch = st.explore_per_round * (2 * spec.nq + 1)  # the observer batch of every exploration call
    med, tq, ty = teach_consensus(k_teach, observer, ends, st.teach_readings, pad_to=batch, agree_px=st.teach_agree_px)
    if ty.shape[1] != spec.ny:
        raise ValueError(f"observer returned readings of width {ty.shape[1]}, the spec says ny={spec.ny}")
    for i, name in enumerate(("start", "goal")):
        missing = ~np.isfinite(med[i, : spec.ns])
        if missing.any():
            pts = sorted(set(np.nonzero(missing)[0] // 2))
            raise ValueError(f"{name} is invalid (MISSING): target points {pts} are not seen there")
    sigma = repeat_noise(tq, ty)
    more = readings_for(sigma, st.teach_precision_px, st.teach_max_readings)
    extra = 0
    if more > st.teach_readings:
        med, extra = teach_refined(jax.random.fold_in(k_teach, 1), observer, ends, med, sigma, more, batch)
    keep = st.prefill_centres * (2 * spec.nq + 1)
    if len(ty) + extra + keep > st.max_measurements:
        raise ValueError(f"the problem's definition takes {len(ty) + extra + keep} readings (teaching {len(ty) + extra}, "
                         f"the prefill {keep}), more than settings.max_measurements={st.max_measurements}")
    centres = prefill_centres(k_centres, start_q, goal_q, st.prefill_centres, st.prefill_spread, spec.limits)
    E = st.explore_per_round
    pad = -len(centres) % E
    centres = np.concatenate([centres, np.repeat(centres[-1:], pad, 0)])
    eqs, eys = [], []
    for j, kj in enumerate(jax.random.split(k_explore, len(centres) // E)):  # calls of the planner's batch
        eq, ey = measure_motions(kj, observer, centres[j * E:(j + 1) * E], st.explore_delta, spec.limits)
        eqs.append(eq)
        eys.append(ey)
    eq, ey = np.concatenate(eqs)[:keep], np.concatenate(eys)[:keep]
    n = len(ty) + len(ey)
    if n > st.memory_capacity:
        raise ValueError(f"prefill makes {n} samples, more than settings.memory_capacity={st.memory_capacity}")
    memory = Memory.from_samples(np.concatenate([tq, eq]), np.concatenate([ty, ey]), capacity=st.memory_capacity)
    return Problem(observer=observer, spec=spec, start_q=ends[0], goal_q=ends[1], start_y=med[0],
                   goal_s=med[1, : spec.ns], memory=memory, measurements=n + extra, exploratory_motions=len(ey))


__all__ = ["Problem", "measure_motions", "prefill_centres", "define"]
