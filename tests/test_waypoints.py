"""Waypoint readings checked against their neighbours' predictions: an outlier goal is replaced, clean ones are kept."""

from __future__ import annotations

import numpy as np
import pytest

from vmrrt.model_free.waypoints import repair


def _line_plan(K=6, nq=4, n=8, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.normal(0, 200, (n, nq))  # one linear view: y = y0 + A q
    q = np.linspace(0, 1, K)[:, None] * rng.normal(0, 0.3, nq)
    y = 300 + q @ A.T + rng.normal(0, 2.0, (K, n))  # 2 px of noise
    return q, y, np.broadcast_to(A, (K, n, nq)).copy()


def test_an_outlier_reading_is_replaced_and_clean_ones_kept():
    q, y, J = _line_plan()
    clean, rep = repair(q, y, J)
    assert not rep.any() and np.allclose(clean, y, atol=1e-3)  # 2 px noise is no outlier
    bad = y.copy()
    bad[3, 2:4] += [250.0, -40.0]  # point 1 of waypoint 3: a random pixel
    fixed, rep = repair(q, bad, J)
    assert rep[3, 1] and rep.sum() == 1
    assert np.abs(fixed[3, 2:4] - y[3, 2:4]).max() < 10.0
    bad[0, :2] += 300.0  # the taught start and goal are kept as they are
    assert not repair(q, bad, J)[1][0].any()


def test_repair_names_bad_shapes():
    with pytest.raises(ValueError, match=r"q \(K, nq\)"):
        repair(np.zeros((3, 4)), np.zeros((2, 8)), np.zeros((3, 8, 4)))
