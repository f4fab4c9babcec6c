"""A plan's waypoint readings checked against their neighbours: outlier readings replaced before servoing.

A waypoint's reading is one camera reading (of a memory sample), so an outlier that slipped past
the planner's robust labels (a random pixel, a swapped point) becomes an image goal of the servo,
which then steers the camera towards a wrong view (and may let the box hide the target) or never
reaches it. The path's own data can tell: the neighbours ``k − 1`` and ``k + 1`` predict the
reading of point ``i`` at waypoint ``k`` through their Jacobians,
``p± = y_{k±1,i} + J_{k±1,i} (q_k − q_{k±1})``. A reading far from both predictions (more than
``tol_px`` and twice their disagreement) while the two agree is an outlier; it is replaced by
their mean. The first and last waypoints (the taught start and goal) are kept.

Model-free: only the plan's joint readings, image readings and Jacobian estimates.

Shapes: ``K`` waypoints, ``n`` image coordinates (``2 ×`` points), ``nq`` joints.

References:
  Shademan, Farahmand, Jägersand, ICRA 2010 (robust Jacobians: readings that disagree with their neighbourhood).
"""

from __future__ import annotations

import numpy as np

TOL_PX = 20.0  # larger than the linear prediction's error over one plan edge (<= 15 px seen on the flagship)


def repair(q, y, J, tol_px: float = TOL_PX) -> tuple[np.ndarray, np.ndarray]:
    """Replaces waypoint readings that disagree with both neighbours' predictions.

    Args:
      q:      waypoint joint angles, rad                                          (K, nq)
      y:      waypoint readings (target features, or all points), NaN: none, px     (K, n)
      J:      Jacobian estimates of those rows, px/rad                             (K, n, nq)
      tol_px: a reading this far (or more) from both predictions is an outlier, px

    Returns:
      (repaired readings (K, n), replaced points (K, n // 2) bool)
    """
    q, y, J = np.asarray(q, np.float64), np.asarray(y, np.float64), np.asarray(J, np.float64)
    if q.ndim != 2 or y.ndim != 2 or J.ndim != 3 or not (len(q) == len(y) == len(J)) or J.shape[1] < y.shape[1] or y.shape[1] % 2:
        raise ValueError(f"repair needs q (K, nq), y (K, n) with n even and J (K, >= n, nq), got {q.shape}, {y.shape}, {J.shape}")
    K, n = y.shape
    J = J[:, :n]
    out = y.copy()
    replaced = np.zeros((K, n // 2), bool)
    for k in range(1, K - 1):
        pm = (y[k - 1] + J[k - 1] @ (q[k] - q[k - 1])).reshape(-1, 2)
        pp = (y[k + 1] + J[k + 1] @ (q[k] - q[k + 1])).reshape(-1, 2)
        s = y[k].reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            dm, dp = np.linalg.norm(s - pm, axis=1), np.linalg.norm(s - pp, axis=1)
            agree = np.linalg.norm(pm - pp, axis=1)
            bad = (np.minimum(dm, dp) > np.maximum(tol_px, 2.0 * agree)) & (agree <= tol_px)
        bad &= np.all(np.isfinite(s), axis=1)
        fixed = out[k].reshape(-1, 2)
        fixed[bad] = 0.5 * (pm[bad] + pp[bad])
        replaced[k] = bad
    return out.astype(np.float32), replaced


__all__ = ["TOL_PX", "repair"]
