"""Problem definition: an observer, the model-free spec, start and goal taught by showing, a memory.

Teaching by showing: the robot is put at a keyframe and the camera's readings there are
taken ``teach_readings`` times; the per-coordinate median is the taught reading (robust to
outlier readings; a point is missing when most readings miss it). The memory is pre-filled
by exploratory orthogonal motions (``vmrrt.explore``) around centres spread about the
start-goal segment in joint space. Every reading is counted as a measurement.

Nothing here sees a model: only ``observer(key, q) -> y``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.explore import explore
from vmrrt.memory import Memory
from vmrrt.planner.settings import PlannerSettings
from vmrrt.types import Spec

Observer = Callable[[jax.Array, jax.Array], jax.Array]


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


def teach(key: jax.Array, observer: Observer, q, n: int = 5, pad_to: int | None = None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Readings at each configuration taken ``n`` times and their median.

    Args:
      key:      PRNG key passed to the observer
      observer: ``(key, q (B, nq)) -> y (B, ny)``
      q:        configurations to teach, rad                          (m, nq)
      n:        readings per configuration
      pad_to:   call the observer with this many rows (extra rows repeat the last
                configuration and are discarded), so a jitted camera sees one batch size

    Returns:
      median reading per configuration (NaN pair where most readings miss the point) (m, ny),
      the raw configurations (m * n, nq) and readings (m * n, ny).
    """
    q = np.asarray(q, np.float32)
    reps = np.repeat(q, n, axis=0)
    call = reps if pad_to is None or pad_to <= len(reps) else np.concatenate([reps, np.repeat(reps[-1:], pad_to - len(reps), 0)])
    y = np.asarray(observer(key, jnp.asarray(call)), np.float32)[: len(reps)]
    m, ny = q.shape[0], y.shape[1]
    Y = y.reshape(m, n, ny // 2, 2)
    seen = np.all(np.isfinite(Y), axis=-1)  # (m, n, npts)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(np.where(seen[..., None], Y, np.nan), axis=1)  # (m, npts, 2)
    med[seen.sum(1) * 2 <= n] = np.nan
    return med.reshape(m, ny).astype(np.float32), reps, y


def prefill_centres(key: jax.Array, start_q, goal_q, n: int, spread: float, limits) -> np.ndarray:
    """Start, goal, 8 centres close around them, the rest about the start-goal segment (Gaussian, std ``spread``): (n, nq)."""
    start_q, goal_q = np.asarray(start_q, np.float32), np.asarray(goal_q, np.float32)
    k_t, k_n = jax.random.split(key)
    m = max(n - 2, 0)
    t = np.asarray(jax.random.uniform(k_t, (m, 1)))
    noise = np.asarray(jax.random.normal(k_n, (m, start_q.shape[0]))) * spread
    c = start_q + t * (goal_q - start_q) + noise
    lo, hi = limits
    c = np.clip(c, lo, hi)
    # the first centres sit close around start and goal (std spread / 5): the roots' Jacobians need
    # neighbours beyond one exploration's 2 readings per joint to be robust to outliers
    near = min(m, 8)
    ends = np.where((np.arange(near) % 2 == 0)[:, None], start_q, goal_q)
    c[:near] = np.clip(ends + noise[:near] / 5.0, lo, hi)
    return np.concatenate([start_q[None], goal_q[None], c])[:n].astype(np.float32)


def define(key: jax.Array, observer: Observer, spec: Spec, start_q, goal_q,
           settings: PlannerSettings | None = None) -> Problem:
    """Teaches start and goal by showing and pre-fills a memory by exploration through ``observer``.

    Raises ValueError when a keyframe has a shape other than (nq,), is not finite, or when the
    camera does not see every target point at the start or the goal.
    """
    st = settings or PlannerSettings()
    for name, q in (("start_q", start_q), ("goal_q", goal_q)):
        a = np.asarray(q)
        if a.shape != (spec.nq,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be {spec.nq} finite joint angles, got {a.tolist()}")
    k_teach, k_centres, k_explore = jax.random.split(key, 3)
    ends = np.stack([start_q, goal_q]).astype(np.float32)
    batch = st.explore_per_round * (2 * spec.nq + 1)  # the observer batch of every exploration call
    med, tq, ty = teach(k_teach, observer, ends, st.teach_readings, pad_to=batch)
    if ty.shape[1] != spec.ny:
        raise ValueError(f"observer returned readings of width {ty.shape[1]}, the spec says ny={spec.ny}")
    for i, name in enumerate(("start", "goal")):
        missing = ~np.isfinite(med[i, : spec.ns])
        if missing.any():
            pts = sorted(set(np.nonzero(missing)[0] // 2))
            raise ValueError(f"{name} is invalid (MISSING): target points {pts} are not seen there")
    centres = prefill_centres(k_centres, start_q, goal_q, st.prefill_centres, st.prefill_spread, spec.limits)
    E = st.explore_per_round
    pad = -len(centres) % E
    centres = np.concatenate([centres, np.repeat(centres[-1:], pad, 0)])
    eqs, eys = [], []
    for j, kj in enumerate(jax.random.split(k_explore, len(centres) // E)):  # calls of the planner's batch
        ex = explore(kj, observer, jnp.asarray(centres[j * E:(j + 1) * E]), st.explore_delta, spec.limits)
        eqs.append(np.asarray(ex.q, np.float32))
        eys.append(np.asarray(ex.y, np.float32))
    keep = st.prefill_centres * (2 * spec.nq + 1)
    eq, ey = np.concatenate(eqs)[:keep], np.concatenate(eys)[:keep]
    n = len(ty) + len(ey)
    if n > st.memory_capacity:
        raise ValueError(f"prefill makes {n} samples, more than settings.memory_capacity={st.memory_capacity}")
    memory = Memory.create(st.memory_capacity, spec.nq, spec.ny).add(np.concatenate([tq, eq]), np.concatenate([ty, ey]))
    return Problem(observer=observer, spec=spec, start_q=ends[0], goal_q=ends[1], start_y=med[0],
                   goal_s=med[1, : spec.ns], memory=memory, measurements=n, exploratory_motions=len(ey))


__all__ = ["Problem", "teach", "prefill_centres", "define"]
