"""A connected path made short and smooth on the device: shortcut, optax smoothing, the final check.

Two jitted calls finish ``chunk`` paths at once (``vmap`` over paths; a batch of plans uses
``finish_chunk()``), padded to a few fixed shapes (``slots``: powers of two, at least
``MIN_SLOTS``; a path of K waypoints repeats its last one). For each path:

1. **shortcut** (on ``slots(K)`` waypoint slots): every edge ``(i, j)`` with ``0 < j - i <= WINDOW``
   and, beyond the path's own edges, at most ``shortcut_max`` long in joint space (the edge check
   predicts readings with the end points' Jacobians, which hold over short edges only) is checked
   at ``L`` points (only those edges: at most ``edge_slots`` of them, the path's own first, then by
   window; about a fifth of the ``Kb × W`` pairs qualify); the shortest path over the edges that pass
   (dynamic programming on the waypoint order) is kept;
2. **smoothing** (``settings.smooth``; on ``slots(K')`` slots of the shortcut path's K' waypoints:
   the descent's cost grows faster than linearly with the slots, so sizing it to the shorter path
   halves it): ``vmrrt.model_free.planner.smooth``'s optax descent; the result is re-checked at
   ``L`` points and kept only when every edge passes and the path got shorter, so no margin of a
   returned path is ever below the safety margin.

Shapes: ``chunk`` paths, ``Kb`` waypoint slots, ``W`` the shortcut window.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.exported import exported_jit
from vmrrt.model_free.compile_clock import TRACES
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.smooth import BARRIER_POINTS, descent
from vmrrt.model_free.validity import Thresholds, check_edge
from vmrrt.types import Spec

WINDOW = 8  # shortcut edges reach at most this many waypoints ahead
MIN_SLOTS = 16  # fewest waypoint slots of a compiled call (raw paths have 15-30 waypoints, shortcut ones 9-20)
CPU_CHUNK, ACCELERATOR_CHUNK = 8, 128  # paths per call when a batch of plans is finished


def finish_chunk() -> int:
    """Paths per call when a batch is finished: a CPU gains nothing from more, an accelerator needs many."""
    return CPU_CHUNK if jax.default_backend() == "cpu" else ACCELERATOR_CHUNK


def edge_slots(Kb: int, W: int) -> int:
    """Edges the shortcut of a path on ``Kb`` waypoint slots checks at most: three times its waypoints (its own
    ``Kb - 1`` edges and the shortcuts within ``shortcut_max``: on 64 flagship paths at most 2.3 a waypoint slot), at most ``Kb W``."""
    return min(3 * Kb, Kb * W)


def slots(K: int) -> int:
    """Waypoint slots for a path of K waypoints: the power of two at or above K, at least ``MIN_SLOTS``."""
    return max(MIN_SLOTS, 1 << (max(K, 1) - 1).bit_length())


def _edges(spec: Spec, q, y, J, a, b, th: Thresholds, L: int):
    """Edges ``a -> b`` (index arrays of one shape) checked at L points: EdgeValidity of that shape."""
    flat = lambda i: i.reshape(-1)  # noqa: E731
    ev = jax.vmap(lambda i, j: check_edge(spec, q[i], y[i], J[i], q[j], y[j], J[j], th, L, True))(flat(a), flat(b))
    return jax.tree.map(lambda v: v.reshape(a.shape), ev)


def usable_edges(spec: Spec, q, y, J, K, th: Thresholds, shortcut_max, L: int, W: int):
    """Which edges ``(i, i + w)`` (w = 1 .. W) of a path of ``K`` waypoints (on ``Kb`` slots) the shortcut may
    take: a candidate (the path's own edge, or at most ``shortcut_max`` long) among the first ``edge_slots``
    candidates that passes its check at ``L`` points. Returns (usable (Kb, W) bool, length (Kb, W))."""
    Kb = q.shape[0]
    i = jnp.arange(Kb)[:, None]
    j = i + jnp.arange(1, W + 1)[None]  # (Kb, W)
    jc = jnp.minimum(j, Kb - 1)
    length = jnp.linalg.norm(q[jc] - q[i], axis=-1)
    candidate = (j < K) & ((j == i + 1) | (length <= shortcut_max))
    # only candidates are checked: the first E of them in window order (the path's own edges first, then
    # the shortest shortcuts), E = edge_slots(Kb, W); a candidate beyond them counts as failing
    E = edge_slots(Kb, W)
    sel = jnp.nonzero(candidate.T.reshape(-1), size=E, fill_value=Kb * W)[0]  # (E,) flat (window, waypoint)
    live = sel < Kb * W
    sw, si = jnp.minimum(sel, Kb * W - 1) // Kb, jnp.minimum(sel, Kb * W - 1) % Kb
    ev = _edges(spec, q, y, J, si, jc[si, sw], th, L)
    usable = jnp.zeros((Kb, W), bool).at[jnp.where(live, si, Kb), sw].set(ev.valid, mode="drop")
    return usable, length


def shortcut_one(spec: Spec, q, y, J, K, th: Thresholds, shortcut_max, L: int, enabled: bool):
    """The shortest sub-path over edges that pass; returns (keep (Kb,) bool, kept K)."""
    Kb = q.shape[0]
    W = WINDOW if enabled else 1
    usable, length = usable_edges(spec, q, y, J, K, th, shortcut_max, L, W)

    def step(jj, c):
        cost, prev = c
        src = jj - jnp.arange(1, W + 1)
        ok = (src >= 0) & usable[jnp.maximum(src, 0), jnp.arange(W)]
        via = jnp.where(ok, cost[jnp.maximum(src, 0)] + length[jnp.maximum(src, 0), jnp.arange(W)], jnp.inf)
        b = jnp.argmin(via)
        return cost.at[jj].set(via[b]), prev.at[jj].set(src[b])

    cost, prev = jax.lax.fori_loop(1, Kb, step, (jnp.full(Kb, jnp.inf).at[0].set(0.0), jnp.full(Kb, -1, jnp.int32)))
    reached = jnp.isfinite(cost[jnp.maximum(K - 1, 0)])

    def back(c):
        node, keep = c
        return prev[node], keep.at[node].set(True)

    _, keep = jax.lax.while_loop(lambda c: c[0] > 0, back, (K - 1, jnp.zeros(Kb, bool).at[0].set(True)))
    keep = jnp.where(reached, keep, jnp.arange(Kb) < K)  # a path edge failed its check: keep the path as it is
    return keep, jnp.sum(keep).astype(jnp.int32)


def _compact(keep, *arrays):
    """The rows of ``arrays`` where ``keep``, first, then the last kept row repeated."""
    Kb = keep.shape[0]
    order = jnp.argsort(~keep, stable=True)
    n = jnp.sum(keep)
    idx = jnp.where(jnp.arange(Kb) < n, order, order[jnp.maximum(n - 1, 0)])
    return tuple(a[idx] for a in arrays)


def _path_length(q, K):
    d = jnp.linalg.norm(jnp.diff(q, axis=0), axis=1)
    return jnp.sum(jnp.where(jnp.arange(q.shape[0] - 1) < K - 1, d, 0.0))


def _thresholds(w) -> Thresholds:
    return Thresholds(w[0], w[1], w[2], jnp.int32(3))


@exported_jit(static_argnums=(0, 1))
def _shortcut(spec: Spec, static: tuple, q, y, J, K, w):
    """Every path of the batch shortcut and compacted (its kept waypoints first): (q, y, J, K) per path."""
    TRACES["finish"] += 1
    L, do_shortcut = static

    def one(q, y, J, K):
        keep, K = shortcut_one(spec, q, y, J, K, _thresholds(w), w[3], L, do_shortcut)
        return _compact(keep, q, y, J) + (K,)

    return jax.vmap(one)(q, y, J, K)


@exported_jit(static_argnums=(0, 1))
def _smooth_check(spec: Spec, static: tuple, q, y, J, K, w):
    """Every path of the batch smoothed (when that passes) and checked: (q, y, fov, occ, valid, smoothed) per path."""
    TRACES["finish"] += 1
    L, steps, do_smooth = static
    margin_px, margin_rad, _, _, radius, lr, buffer, weight = (w[i] for i in range(8))
    th = _thresholds(w)
    run = descent(spec, q.shape[1], min(L, BARRIER_POINTS), steps)

    def one(q, y, J, K):
        k = jnp.arange(q.shape[0])
        a, b = k[:-1], k[1:]
        if do_smooth:
            movable = (k > 0) & (k < K - 1)
            delta = run(q, y, J, movable, jnp.stack([margin_px, margin_rad, buffer, weight]), radius, lr)
            qs, ys = q + delta, y + jnp.einsum("kij,kj->ki", J, delta)
            ev = _edges(spec, qs, ys, J, a, b, th, L)
            live = a < K - 1
            better = (jnp.all(ev.valid | ~live) & jnp.all(jnp.isfinite(delta)) & (K >= 3)
                      & (_path_length(qs, K) < _path_length(q, K)))
            q, y = jnp.where(better, qs, q), jnp.where(better, ys, y)
        else:
            better = jnp.bool_(False)
        ev = _edges(spec, q, y, J, a, b, th, L)
        return q, y, ev.fov_margin, ev.occlusion_margin, ev.valid, better

    return jax.vmap(one)(q, y, J, K)


def finish_paths(spec: Spec, st: PlannerSettings, paths: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 chunk: int = 1) -> list[dict]:
    """The returned form of connected paths (each edge already passed its re-check at ``L``).

    Args:
      spec:   scene spec
      st:     settings (``shortcut``, ``shortcut_max``, ``smooth*``, margins, ``L``)
      paths:  per path ``(q (K, nq), y (K, ny), J (K, ny, nq))``, path-consistent Jacobians
      chunk:  paths per compiled call (the last call padded): a path's result depends on its
              waypoint slots and this count only, not on the other paths of its call

    Returns:
      per path a dict: ``q`` (K', nq), ``y`` (K', ny), ``J`` (K', ny, nq), ``fov_margin`` and
      ``occlusion_margin`` of its edges (K' - 1,), ``smoothed`` (bool).

    Raises:
      RuntimeError: a returned edge that fails its own check (never expected: the shortcut keeps only
        edges that pass, smoothing only results that pass).
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    w = np.array([st.margin_px, st.margin_rad, st.min_singular, st.shortcut_max, st.smooth_radius, st.smooth_lr,
                  st.smooth_buffer, st.smooth_weight], np.float32)
    result = []
    for c in range(0, len(paths), chunk):
        part = paths[c:c + chunk]
        Kb = slots(max(len(p[0]) for p in part))
        pad = lambda a: np.concatenate([a, np.repeat(a[-1:], Kb - len(a), 0)])  # noqa: E731
        rows = [tuple(pad(np.asarray(a, np.float32)) for a in p) for p in part]
        rows += [rows[0]] * (chunk - len(rows))
        q, y, J = (np.stack([r[i] for r in rows]) for i in range(3))
        K = np.array([len(p[0]) for p in part] + [len(part[0][0])] * (chunk - len(part)), np.int32)
        q, y, J, K = jax.device_get(_shortcut(spec, (st.L, st.shortcut), q, y, J, K, w))
        Ks = slots(int(np.max(K)))  # the shortcut paths' slots (their waypoints come first)
        q, y, J = q[:, :Ks], y[:, :Ks], J[:, :Ks]
        out = jax.device_get(_smooth_check(spec, (st.L, st.smooth_steps, st.smooth), q, y, J, K, w))
        for i in range(len(part)):
            k = int(K[i])
            valid = out[4][i][: k - 1]
            if not np.all(valid):
                raise RuntimeError(f"path {c + i}: a finished edge fails its own check "
                                   f"(edges {np.nonzero(~valid)[0].tolist()})")
            result.append(dict(q=out[0][i][:k], y=out[1][i][:k], J=J[i][:k], fov_margin=out[2][i][: k - 1],
                               occlusion_margin=out[3][i][: k - 1], smoothed=bool(out[5][i])))
    return result


__all__ = ["finish_paths", "shortcut_one", "usable_edges", "edge_slots", "slots", "WINDOW", "MIN_SLOTS", "finish_chunk"]
