"""Path consistency of the waypoints' Jacobians: a gross estimate takes a neighbour's, good ones stay."""

from __future__ import annotations

import numpy as np

from vmrrt.model_free.planner.consistency import GROSS_PX, consistent_jacobians, prediction_error


def _path(K=8, seed=0):
    """Waypoints of a smooth map y(q) = A q + 30 sin(B q) (ny = 8, nq = 4), 0.1 rad apart, 0.5 px noise."""
    rng = np.random.default_rng(seed)
    A, B = rng.normal(0, 400, (8, 4)), rng.normal(0, 1, (8, 4))
    y_of = lambda q: A @ q + 30 * np.sin(B @ q)  # noqa: E731
    J_of = lambda q: A + 30 * np.cos(B @ q)[:, None] * B  # noqa: E731
    q = np.cumsum(np.full((K, 4), 0.05), axis=0)
    y = np.stack([y_of(x) for x in q]) + rng.normal(0, 0.5, (K, 8))
    J = np.stack([J_of(x) for x in q])
    return q, y, J


def test_good_path_keeps_every_estimate():
    q, y, J = _path()
    out, replaced = consistent_jacobians(q, y, J, ns=8)
    assert not replaced.any()
    np.testing.assert_allclose(out, J.astype(np.float32))
    assert max(prediction_error(q, y, J[k], k, k + 1, 8) for k in range(len(q) - 1)) < GROSS_PX


def test_gross_estimate_takes_a_neighbours():
    q, y, J = _path()
    bad = J.copy()
    bad[3] = -2.0 * J[3]  # off by three times its size
    bad[0, :, 1] = 0.0  # the start root's slope of joint 2 lost
    out, replaced = consistent_jacobians(q, y, bad, ns=8)
    assert replaced.tolist() == [True, False, False, True, False, False, False, False]
    for k in (0, 3):
        rel = np.linalg.norm(out[k] - J[k]) / np.linalg.norm(J[k])
        assert rel < 0.1, (k, rel)
    np.testing.assert_array_equal(out[~replaced], bad[~replaced].astype(np.float32))


def test_nan_points_are_ignored_and_single_waypoints_pass():
    q, y, J = _path(K=3)
    y[1, :2] = np.nan  # point 0 not delivered at waypoint 1
    out, replaced = consistent_jacobians(q, y, J, ns=8)
    assert np.all(np.isfinite(out)) and not replaced.any()
    out1, rep1 = consistent_jacobians(q[:1], y[:1], J[:1], ns=8)
    assert not rep1.any() and out1.shape == (1, 8, 4)
