"""The planner's whole state as one typed pytree: memory, both trees, queues, counters, status, path.

Everything a plan needs between two rounds lives in fixed-capacity device arrays, so that one
compiled round (``vmrrt.model_free.planner.rounds``) maps a state to the next and a whole plan is
one ``lax.while_loop`` (``vmrrt.model_free.planner.loop``). Trees hold raw data points: a node
carries the memory row it came from (``START_ROW`` / ``GOAL_ROW`` for the taught roots), and
``node_of`` maps a row to its node so that a data point enters a tree at most once. A cut node
(its edge failed the path's re-check) keeps its slot, is never the nearest node again and its
data point never re-enters its tree.

Shapes: ``cap`` memory rows, ``T`` nodes per tree, ``B`` samples per round, ``E`` exploration
centres per round, ``P`` path waypoints at most, ``nq`` joints, ``ny`` reading coordinates.
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp

from vmrrt.types import Reason

START_ROW, GOAL_ROW = -1, -2  # memory rows of the taught roots
CUT_Q = 1.0e3  # joint angles of a cut node in the search view, rad: never the nearest node


class Status(enum.IntEnum):
    """Where a plan stands; every value but RUNNING ends it."""

    RUNNING = 0
    SOLVED = 1
    ROUNDS = 2  # round budget exhausted
    SAMPLES = 3  # sample budget exhausted
    TREE_FULL = 4  # a tree reached its capacity
    PATH_TOO_LONG = 5  # a connected path had more waypoints than the path buffer holds
    TIME = 6  # wall-clock budget exhausted (host mode only)

    def describe(self, st) -> str:
        return {Status.ROUNDS: f"round budget exhausted ({st.max_rounds} rounds)",
                Status.SAMPLES: f"sample budget exhausted ({st.max_samples} samples)",
                Status.TREE_FULL: f"tree capacity {st.tree_capacity} reached",
                Status.PATH_TOO_LONG: "a connected path had more waypoints than the path buffer holds",
                Status.TIME: f"time budget exhausted ({st.max_time_s} s)",
                Status.RUNNING: "no solution", Status.SOLVED: ""}[self]


class Stat(enum.IntEnum):
    """Counters of ``PlannerState.stats``."""

    MEASUREMENTS = 0
    EXPLORATORY_MOTIONS = 1
    OUTLIERS_REPLACED = 2
    OUTLIERS_DROPPED = 3
    DEFERRED = 4
    UNCONNECTED = 5
    PATHS_REJECTED = 6
    NODES_CUT = 7


BITS = 64  # Reason bit sets 0 .. 63
PREDICTED = BITS  # reasons[PREDICTED + bits]: an end without data predicted occupied for these reasons
NODATA_UNKNOWN = 2 * BITS  # an end without data whose readings the node's model cannot predict
NODATA_EXPLORED = 2 * BITS + 1  # an end without data predicted free: explored
N_REASONS = 2 * BITS + 2


def reason_name(i: int) -> str:
    """The rejection a bin of ``PlannerState.reasons`` counts (the failure message's words)."""
    if i == NODATA_UNKNOWN:
        return "NODATA (no prediction)"
    if i == NODATA_EXPLORED:
        return "NODATA (explored)"
    if i >= PREDICTED:
        return f"predicted {Reason.describe(i - PREDICTED)}"
    return Reason.describe(i)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlannerState:
    """One plan between two rounds.

    Attributes:
      mq, my, mv:   memory: joint angles, readings (NaN: not delivered), filled rows   (cap, nq), (cap, ny), (cap,)
      free:         rows whose own reading is a free point (where sampling heads)        (cap,)
      label:        rows' labels: 0 unknown, 1 inlier, 2 outlier                          (cap,) int8
      count:        memory rows filled                                                     ()
      tq, ty, tJ:   tree nodes: joint angles, readings, Jacobians        (2, T, nq), (2, T, ny), (2, T, ny, nq)
      parent, row:  parent node (-1: root), memory row of the data point                   (2, T)
      alive:        not cut                                                                (2, T)
      tn:           nodes filled per tree                                                  (2,)
      node_of:      node holding memory row r at ``r mod (cap + 2)``, -1 none              (2, cap + 2)
      seen_lo, seen_hi, seen: box of the rows that see the target (``seen``: any)         (nq,), (nq,), ()
      pend_q, pend_w, pend_n: extension ends retried next round (explored, deferred)      (B, nq), (B,), ()
      req_q, req_n: exploration centres the round asks the observer to measure             (E, nq), ()
      key, explore_key: PRNG keys of the next round and of this round's exploration
      rounds, samples: rounds run, random samples drawn                                    ()
      stats:        counters, indexed by ``Stat``                                          (len(Stat),)
      reasons:      rejections per kind (``reason_name``)                                  (N_REASONS,)
      status:       a ``Status``                                                           ()
      solution:     the last connection ``(tree, node there, node of the other tree, shared)`` (4,)
      path_q, path_y, path_J: the accepted path, start to goal, path-consistent Jacobians  (P, nq), (P, ny), (P, ny, nq)
      path_swapped: a waypoint took a path neighbour's Jacobian                           (P,)
      path_n:       waypoints of the accepted path (0: none)                               ()
    """

    mq: jax.Array
    my: jax.Array
    mv: jax.Array
    free: jax.Array
    label: jax.Array
    count: jax.Array
    tq: jax.Array
    ty: jax.Array
    tJ: jax.Array
    parent: jax.Array
    row: jax.Array
    alive: jax.Array
    tn: jax.Array
    node_of: jax.Array
    seen_lo: jax.Array
    seen_hi: jax.Array
    seen: jax.Array
    pend_q: jax.Array
    pend_w: jax.Array
    pend_n: jax.Array
    req_q: jax.Array
    req_n: jax.Array
    key: jax.Array
    explore_key: jax.Array
    rounds: jax.Array
    samples: jax.Array
    stats: jax.Array
    reasons: jax.Array
    status: jax.Array
    solution: jax.Array
    path_q: jax.Array
    path_y: jax.Array
    path_J: jax.Array
    path_swapped: jax.Array
    path_n: jax.Array

    def replace(self, **kw) -> "PlannerState":
        return dataclasses.replace(self, **kw)

    @property
    def capacity(self) -> int:
        return self.mq.shape[-2]

    def cond_update(self, pred, fn, fields: tuple[str, ...]) -> "PlannerState":
        """``fn(self)`` where ``pred``, else ``self``; ``fn`` may change only ``fields``.

        A ``lax.cond`` whose output is those fields alone: a cond over the whole state copies all of
        it (3 MB at the default capacities) through the untaken branch every round, and under ``vmap``
        selects all of it. A field outside ``fields`` that ``fn`` changes would be lost: ValueError (at
        trace time) names it."""
        pick = lambda s: {f: getattr(s, f) for f in fields}  # noqa: E731

        def taken(s):
            out = fn(s)
            lost = [f.name for f in dataclasses.fields(out) if f.name not in fields and getattr(out, f.name) is not getattr(s, f.name)]
            if lost:
                raise ValueError(f"cond_update: the function changes {lost}, which are not among the fields {fields}")
            return pick(out)

        return self.replace(**jax.lax.cond(pred, taken, pick, self))

    def search_view(self) -> tuple[jax.Array, jax.Array]:
        """``(tq, ty)`` for the nearest-node search: cut nodes far away in joint space and unread."""
        a = self.alive[..., None]
        return jnp.where(a, self.tq, jnp.float32(CUT_Q)), jnp.where(a, self.ty, jnp.float32(jnp.nan))


__all__ = ["PlannerState", "Status", "Stat", "reason_name", "START_ROW", "GOAL_ROW", "CUT_Q", "N_REASONS",
           "PREDICTED", "NODATA_UNKNOWN", "NODATA_EXPLORED", "BITS"]
