"""Path shortcutting over checked edges: every candidate shortcut checked in one batched call.

Candidates are the path's own edges and every pair of waypoints ``(i, j)``, ``j > i + 1``,
at most ``shortcut_max`` apart in joint space (the edge check predicts readings with the end
points' Jacobians, which hold over short edges only). The shortest path over the edges
that pass (dynamic programming on the waypoint order) is kept, so no margin of the result
is below the safety margin that the check enforces.
"""

from __future__ import annotations

import numpy as np

from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.types import Spec
from vmrrt.model_free.validity import check_edges

BUCKET = 256  # edges per check_edges call at most
MIN_BUCKET = 16  # fewest edges per call: calls pad to a power of two in [MIN_BUCKET, BUCKET] (5 compilations)


def _bucket(n: int) -> int:
    return min(BUCKET, max(MIN_BUCKET, 1 << (n - 1).bit_length()))


def edge_checks(spec: Spec, q, y, J, pairs, st: PlannerSettings) -> dict[str, np.ndarray]:
    """Validity and margins of the edges ``pairs`` (E, 2) between waypoints, in calls of a few fixed sizes.

    A path's ~15 edges are one call of 16, not of 256 (the re-check, shortcut and smoothing check
    each cost a sixteenth)."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    out = {n: [] for n in ("valid", "fov_margin", "occlusion_margin", "joint_margin", "reasons")}
    for c in range(0, len(pairs), BUCKET):
        p = pairs[c:c + BUCKET]
        pad = np.concatenate([p, np.repeat(p[:1], _bucket(len(p)) - len(p), 0)])
        a, b = pad[:, 0], pad[:, 1]
        e = check_edges(spec, q[a], y[a], J[a], q[b], y[b], J[b], L=st.L, margin_px=st.margin_px,
                        margin_rad=st.margin_rad, min_singular=st.min_singular, singular=True)
        for n in out:
            out[n].append(np.asarray(getattr(e, n))[: len(p)])
    return {n: (np.concatenate(v) if v else np.zeros(0)) for n, v in out.items()}


def shortcut(spec: Spec, q, y, J, st: PlannerSettings) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Shortest sub-sequence of the waypoints joined by edges that pass the check.

    Args:
      spec: scene spec
      q, y, J: waypoints (K, nq), (K, ny), (K, ny, nq)
      st:   settings (``shortcut_max``, margins, ``L``)

    Returns:
      kept waypoint indices (first 0, last K - 1), and the checks of the kept edges
      (``valid``, ``fov_margin``, ``occlusion_margin``, ``joint_margin``, ``reasons``; (K' - 1,)).
    """
    K = len(q)
    if K < 2:
        return np.arange(K), {n: np.zeros(0) for n in ("valid", "fov_margin", "occlusion_margin", "joint_margin", "reasons")}
    pairs = [(i, i + 1) for i in range(K - 1)]
    if st.shortcut:
        pairs += [(i, j) for i in range(K) for j in range(i + 2, K) if np.linalg.norm(q[j] - q[i]) <= st.shortcut_max]
    chk = edge_checks(spec, q, y, J, pairs, st)
    ok = {p: k for k, p in enumerate(pairs) if chk["valid"][k]}
    cost = np.full(K, np.inf)
    prev = np.full(K, -1)
    cost[0] = 0.0
    for j in range(1, K):
        for i in range(j):
            k = ok.get((i, j))
            if k is not None and cost[i] + np.linalg.norm(q[j] - q[i]) < cost[j]:
                cost[j], prev[j] = cost[i] + np.linalg.norm(q[j] - q[i]), i
    if not np.isfinite(cost[-1]):  # a path edge failed its re-check: keep the path as it is
        keep = np.arange(K)
    else:
        keep, j = [K - 1], K - 1
        while j > 0:
            j = int(prev[j])
            keep.append(j)
        keep = np.array(keep[::-1])
    idx = [pairs.index((int(a), int(b))) for a, b in zip(keep[:-1], keep[1:])]
    return keep, {n: v[idx] for n, v in chk.items()}


__all__ = ["shortcut", "edge_checks", "BUCKET"]
