"""Exploratory motions through an observer: layout, differences, NaN fallbacks, limits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reference_jacobian import NQ, NY, synthetic_features
from vmrrt.model_free.explore import explore, motions

_FD_TOL = 1e-2  # relative: central differences at delta = 1e-3 rad in float32 pixels


def observer(key, q):
    return jax.vmap(synthetic_features)(q)


def test_motions_layout_and_limits():
    q = jnp.array([[0.0, 0.1, 0.2, 0.3]])
    Q = np.asarray(motions(q, 0.05))
    assert Q.shape == (1, 2 * NQ + 1, NQ)
    np.testing.assert_allclose(Q[0, 0], q[0])
    np.testing.assert_allclose(Q[0, 1] - q[0], [0.05, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(Q[0, 2] - q[0], [-0.05, 0, 0, 0], atol=1e-7)
    Q = np.asarray(motions(q, 0.5, limits=(-np.ones(NQ) * 0.2, np.ones(NQ) * 0.5)))
    assert Q.min() >= -0.2 - 1e-7 and Q.max() <= 0.5 + 1e-7


def test_explore_recovers_the_jacobian_and_returns_samples():
    q = jnp.array([[0.05, -0.1, 0.1, 0.2], [0.0, 0.0, 0.0, 0.0]])
    ex = explore(jax.random.key(0), observer, q, delta=1e-3)
    assert ex.q.shape == (2 * (2 * NQ + 1), NQ) and ex.y.shape == (2 * (2 * NQ + 1), NY)
    np.testing.assert_allclose(ex.y, observer(None, ex.q), rtol=1e-6)
    Jt = np.asarray(jax.vmap(jax.jacfwd(synthetic_features))(q))
    for b in range(2):
        assert np.linalg.norm(ex.J[b] - Jt[b]) / np.linalg.norm(Jt[b]) < _FD_TOL
    assert np.all(ex.J_ok) and np.all(ex.point_ok)
    one = explore(jax.random.key(0), observer, q[0], delta=1e-3)  # unbatched centre
    np.testing.assert_allclose(one.J[0], ex.J[0], rtol=1e-5, atol=1e-3)


def test_explore_falls_back_on_missing_readings():
    def blinking(key, q):  # point 0 missing at +e0, point 1 at both motions along e1
        y = observer(key, q)
        rows = np.arange(q.shape[0]) % (2 * NQ + 1)
        y = y.at[rows == 1, 0:2].set(jnp.nan)
        return y.at[(rows == 3) | (rows == 4), 2:4].set(jnp.nan)

    q = jnp.array([[0.05, -0.1, 0.1, 0.2]])
    ex = explore(jax.random.key(0), blinking, q, delta=1e-3)
    Jt = np.asarray(jax.jacfwd(synthetic_features)(q[0]))
    assert np.all(np.isfinite(ex.J))
    np.testing.assert_allclose(ex.J[0, 0:2, 0], Jt[0:2, 0], rtol=2e-2)  # one-sided difference
    assert not np.any(ex.J_ok[0, 2:4, 1]) and np.all(ex.J[0, 2:4, 1] == 0)
    np.testing.assert_array_equal(ex.point_ok[0], [True, False] + [True] * (NY // 2 - 2))
    assert np.isnan(ex.y[1, 0])  # the samples keep what was delivered


def test_explore_bad_input():
    with pytest.raises(ValueError, match="delta"):
        explore(jax.random.key(0), observer, jnp.zeros((1, NQ)), delta=0.0)
    with pytest.raises(ValueError, match="centres"):
        explore(jax.random.key(0), observer, jnp.zeros((1, 2, NQ)))
    with pytest.raises(ValueError, match="observer returned"):
        explore(jax.random.key(0), lambda k, q: jnp.zeros((3, NY)), jnp.zeros((1, NQ)))
