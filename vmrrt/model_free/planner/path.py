"""The connected path on the device: extraction, path-consistent Jacobians, the re-check at ``L``, the cut.

When a round connects the trees, the path from the start root to the goal root is gathered into
``P`` fixed slots, each waypoint's Jacobian is replaced by a path neighbour's where that one
predicts the neighbouring readings better (``consistent_jacobians``, the device twin of
``vmrrt.model_free.planner.consistency``), and every edge is checked at ``L`` points. A path
that passes is the plan's; otherwise the first failing edge is cut from its tree with its
subtree (the child of a tree edge, or the node the round added for the connection) and the trees
grow on.

Shapes: ``P`` path slots, ``K`` waypoints of the path (``K <= P``), ``T`` nodes per tree.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vmrrt.model_free.planner.consistency import GAIN, GROSS_PX
from vmrrt.model_free.planner.state import PlannerState, Stat, Status
from vmrrt.model_free.validity import Thresholds, check_edge
from vmrrt.types import Spec

EDGE_CHUNK = 16  # path edges checked per step of the re-check loop


def ancestors(parent: jax.Array, node: jax.Array, P: int) -> tuple[jax.Array, jax.Array]:
    """``node``, its parent, ... up to the root, in ``P`` slots (-1 past the root), and their number."""
    def body(c):
        i, n, out = c
        return i + 1, parent[n], out.at[i].set(n)

    i, _, out = jax.lax.while_loop(lambda c: (c[1] >= 0) & (c[0] < P), body,
                                   (jnp.int32(0), node, jnp.full((P,), -1, jnp.int32)))
    return out, i


def path_nodes(state: PlannerState, P: int):
    """(tree, node) of the connected path from the start root to the goal root, ``P`` slots; its length K
    and whether it fit (K <= P)."""
    w, n_x, n_y, shared = (state.solution[i] for i in range(4))
    ax, lx = ancestors(state.parent[w], n_x, P)
    ay, ly = ancestors(state.parent[1 - w], n_y, P)
    K = lx + ly - shared
    j = jnp.arange(P, dtype=jnp.int32)
    # start -> goal as seen from tree w: its root .. n_x, then n_y (unless shared) .. the other root
    on_x = j < lx
    node = jnp.where(on_x, ax[jnp.clip(lx - 1 - j, 0, P - 1)], ay[jnp.clip(j - lx + shared, 0, P - 1)])
    tree = jnp.where(on_x, w, 1 - w)
    rev = jnp.clip(K - 1 - j, 0, P - 1)  # tree w == 1 grew from the goal: reverse
    node = jnp.where(w == 1, node[rev], node)
    tree = jnp.where(w == 1, tree[rev], tree)
    fits = (lx < P) & (ly < P) & (K <= P)
    live = j < K
    return jnp.where(live, tree, 0), jnp.where(live, node, 0), K, fits


def consistent_jacobians(q, y, J, K, ns: int):
    """``vmrrt.model_free.planner.consistency.consistent_jacobians`` on the first K of P waypoints (float32).

    Returns (J (P, ny, nq), replaced (P,) bool)."""
    P = q.shape[0]
    k = jnp.arange(P)

    def err(c, j):
        """Largest per-point error of waypoint c's Jacobian predicting waypoint j from waypoint k: (P,)."""
        cc, jj = jnp.clip(c, 0, P - 1), jnp.clip(j, 0, P - 1)
        d = y[jj, :ns] - y[:, :ns] - jnp.einsum("kij,kj->ki", J[cc, :ns], q[jj] - q)
        e = jnp.linalg.norm(d.reshape(P, -1, 2), axis=-1)
        e = jnp.max(jnp.where(jnp.isfinite(e), e, -jnp.inf), axis=1)
        e = jnp.where(e == -jnp.inf, jnp.inf, e)
        return jnp.where((j >= 0) & (j < K), e, -jnp.inf)  # a missing neighbour does not count in the max

    def errors(c):
        e = jnp.maximum(err(c, k - 1), err(c, k + 1))
        return jnp.where((c >= 0) & (c < K), e, jnp.inf)

    E = jnp.stack([errors(k), errors(k - 1), errors(k + 1)], axis=1)  # (P, 3): own, previous, next
    best = jnp.argmin(E, axis=1)
    has_near = (K > 1) & (k < K)
    swap = has_near & (best != 0) & (E[:, 0] > jnp.maximum(GROSS_PX, GAIN * jnp.take_along_axis(E, best[:, None], 1)[:, 0]))
    src = jnp.where(best == 1, k - 1, k + 1)
    return jnp.where(swap[:, None, None], J[jnp.clip(src, 0, P - 1)], J), swap


def first_failing_edge(spec: Spec, q, y, J, K, th: Thresholds, L: int):
    """Index of the first edge (k, k+1), k < K - 1, that fails its ``L``-point check; K - 1 when all pass."""
    P = q.shape[0]
    pad = -(P - 1) % EDGE_CHUNK + EDGE_CHUNK
    qp, yp, Jp = (jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)]) for a in (q, y, J))

    def body(c):
        lo, bad = c
        sl = lambda a, o: jax.lax.dynamic_slice_in_dim(a, lo + o, EDGE_CHUNK)  # noqa: E731
        ev = jax.vmap(lambda *a: check_edge(spec, *a, th, L, True))(sl(qp, 0), sl(yp, 0), sl(Jp, 0),
                                                                     sl(qp, 1), sl(yp, 1), sl(Jp, 1))
        e = lo + jnp.arange(EDGE_CHUNK, dtype=jnp.int32)
        fail = (e < K - 1) & ~ev.valid
        return lo + EDGE_CHUNK, jnp.where(jnp.any(fail) & (bad == K - 1), e[jnp.argmax(fail)], bad)

    return jax.lax.while_loop(lambda c: (c[0] < K - 1) & (c[1] == K - 1), body, (jnp.int32(0), K - 1))[1]


def subtree(parent: jax.Array, n: jax.Array, i: jax.Array) -> jax.Array:
    """Node ``i`` and its descendants among the first ``n`` nodes (pointer jumping): (T,) bool."""
    T = parent.shape[0]
    idx = jnp.arange(T)
    dead = (idx == i) & (idx < n)
    anc = parent
    for _ in range(max(1, (T - 1).bit_length())):
        up = jnp.maximum(anc, 0)
        dead = dead | ((anc >= 0) & dead[up])
        anc = jnp.where(anc >= 0, anc[up], -1)
    return dead & (idx < n)


RESOLVED = ("alive", "stats", "status", "path_q", "path_y", "path_J", "path_swapped", "path_n")  # what resolve changes


def resolve(spec: Spec, state: PlannerState, th: Thresholds, L: int) -> PlannerState:
    """The connected path of ``state.solution`` accepted (SOLVED, path stored) or its first failing edge cut;
    it changes the fields ``RESOLVED`` only."""
    P = state.path_q.shape[0]
    tree, node, K, fits = path_nodes(state, P)
    q, y, J = state.tq[tree, node], state.ty[tree, node], state.tJ[tree, node]
    J, swapped = consistent_jacobians(q, y, J, K, spec.ns)
    bad = first_failing_edge(spec, q, y, J, K, th, L)
    ok = bad == K - 1
    # the cut: the child of a failing tree edge, or the connection's node the round added
    w, n_x, n_y, shared = (state.solution[i] for i in range(4))
    ta, a, tb, b = tree[bad], node[bad], tree[jnp.minimum(bad + 1, P - 1)], node[jnp.minimum(bad + 1, P - 1)]
    same = ta == tb
    ct = jnp.where(same, ta, jnp.where(shared == 1, 1 - w, w))
    cn = jnp.where(same, jnp.where(state.parent[ta, b] == a, b, a), jnp.where(shared == 1, n_y, n_x))
    dead = subtree(state.parent[ct], state.tn[ct], cn) & ~ok & fits
    alive = state.alive.at[ct].set(state.alive[ct] & ~dead)
    stats = state.stats.at[Stat.PATHS_REJECTED].add((~ok & fits).astype(jnp.int32))
    stats = stats.at[Stat.NODES_CUT].add(jnp.sum(dead).astype(jnp.int32))
    accept = ok & fits
    status = jnp.where(accept, Status.SOLVED, jnp.where(fits, state.status, Status.PATH_TOO_LONG)).astype(jnp.int32)
    live = jnp.arange(P) < K
    keep = lambda new, old: jnp.where(accept, jnp.where(live.reshape((P,) + (1,) * (new.ndim - 1)), new, jnp.zeros_like(new)), old)  # noqa: E731
    return state.replace(alive=alive, stats=stats, status=status, path_q=keep(q, state.path_q), path_y=keep(y, state.path_y),
                         path_J=keep(J, state.path_J), path_swapped=keep(swapped, state.path_swapped),
                         path_n=jnp.where(accept, K, state.path_n).astype(jnp.int32))


__all__ = ["RESOLVED", "resolve", "path_nodes", "consistent_jacobians", "first_failing_edge", "subtree", "ancestors"]
