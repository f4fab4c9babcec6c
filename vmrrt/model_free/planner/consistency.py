"""Path consistency of the waypoints' Jacobian estimates: a gross estimate is replaced by a neighbour's.

A tree node's Jacobian comes from a robust fit of the ``k`` memory samples nearest to it. Where
those samples are few and structured (one exploratory cross, 2 samples per joint axis, a keyframe's
repeated readings) a single outlier can decide a slope, and about 3 % of the nodes (``k = 32``,
20 % outliers) carry an estimate off by more than its own size. On the path such an estimate is
visible in the data: the waypoints are data points, so ``J_k`` must predict its neighbours' readings,
``y_j ≈ y_k + J_k (q_j − q_k)`` for ``j = k ± 1``, up to the curvature of the map over one edge.
A waypoint whose own estimate mispredicts a neighbouring reading by more than ``GROSS_PX`` takes the
path neighbour's estimate that predicts them best, when that one is at least ``GAIN`` times better;
the servo starts each segment from it and refines it by Broyden updates.

Shapes: ``K`` waypoints, ``ny`` reading coordinates (target then obstacle points), ``nq`` joints.
"""

from __future__ import annotations

import numpy as np

GROSS_PX = 15.0  # a good estimate mispredicts a neighbour <= 0.2 rad away by the map's curvature and noise, a few px
GAIN = 2.0  # the replacement must predict the neighbouring readings at least this many times better


def prediction_error(q: np.ndarray, y: np.ndarray, Jk: np.ndarray, k: int, j: int, ns: int) -> float:
    """Largest per-point pixel error of ``Jk`` (ny, nq) predicting the target reading at waypoint ``j`` from
    waypoint ``k`` (points delivered at both)."""
    d = (y[j, :ns] - y[k, :ns] - Jk[:ns] @ (q[j] - q[k])).reshape(-1, 2)
    e = np.linalg.norm(d, axis=1)
    e = e[np.isfinite(e)]
    return float(e.max()) if e.size else np.inf


def consistent_jacobians(q: np.ndarray, y: np.ndarray, J: np.ndarray, ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Each waypoint's Jacobian, replaced by a path neighbour's where that one predicts the neighbouring readings better.

    Args:
      q:  waypoint joint angles, rad                       (K, nq)
      y:  waypoint readings (data points), px              (K, ny)
      J:  waypoint Jacobian estimates                      (K, ny, nq)
      ns: target coordinates (the rows the check uses)

    Returns:
      (J (K, ny, nq) with gross estimates replaced, replaced (K,) bool: the waypoint took a neighbour's)
    """
    q, y, J = (np.asarray(a, np.float64) for a in (q, y, J))
    K = len(q)
    out, replaced = J.copy(), np.zeros(K, bool)
    for k in range(K):
        near = [j for j in (k - 1, k + 1) if 0 <= j < K]
        if not near:
            continue
        candidates = [k] + near
        errors = [max(prediction_error(q, y, J[c], k, j, ns) for j in near) for c in candidates]
        best = int(np.argmin(errors))
        if best != 0 and errors[0] > max(GROSS_PX, GAIN * errors[best]):
            out[k], replaced[k] = J[candidates[best]], True
    return out.astype(np.float32), replaced


__all__ = ["consistent_jacobians", "prediction_error"]
