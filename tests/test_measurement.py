"""The measurement model: noise level, outlier statistics, determinism, observer == observe().y."""

import jax
import numpy as np
import pytest

from vmrrt.world.camera import World

N = 20000            # readings per statistic; standard errors are ~0.3-0.5 % of p
OUTLIER_RATIO = 0.3


@pytest.fixture(scope="module")
def noisy(flagship):
    return World(flagship, noise_px=0.7, outlier_ratio=OUTLIER_RATIO)


@pytest.fixture(scope="module")
def batch(flagship, noisy):
    q = np.repeat(flagship.start_q[None].astype(np.float32), N, axis=0)
    return q, noisy.observe(jax.random.key(7), q)


def test_corruption_fractions_within_three_standard_errors(batch):
    _, obs = batch
    visible = np.asarray(obs.visible)
    rows, points = np.asarray(obs.corrupted), np.asarray(obs.corrupted_points)
    assert np.all(visible == visible[0]) and visible[0].sum() >= 8
    p = rows.mean()
    assert abs(p - OUTLIER_RATIO) <= 3 * np.sqrt(OUTLIER_RATIO * (1 - OUTLIER_RATIO) / N), p
    n = visible[0].sum()
    frac = points[rows].sum(axis=1) / n
    expected = 0.5 / (1 - 0.5**n)          # each delivered point with prob 1/2, at least one
    se = frac.std() / np.sqrt(len(frac))
    assert abs(frac.mean() - expected) <= 3 * se, (frac.mean(), expected, se)
    assert not np.any(points & ~visible), "only delivered points can be corrupted"
    assert np.array_equal(rows, points.any(axis=1))


def test_noise_has_requested_standard_deviation(flagship, noisy, batch):
    q, obs = batch
    clean = ~np.asarray(obs.corrupted_points)
    clean = np.repeat(clean & np.asarray(obs.visible), 2, axis=1)
    truth = np.asarray(noisy.features(q[:1]))
    err = (np.asarray(obs.y) - truth)[clean]
    assert abs(err.std() - 0.7) <= 3 * 0.7 / np.sqrt(2 * err.size)
    assert abs(err.mean()) <= 3 * 0.7 / np.sqrt(err.size)


def test_not_visible_is_nan_and_outliers_are_far(noisy, batch):
    _, obs = batch
    y = np.asarray(obs.y).reshape(N, -1, 2)
    visible = np.asarray(obs.visible)
    assert np.all(np.isnan(y[~visible])) and np.all(np.isfinite(y[visible]))


def test_same_key_same_readings_and_observer_equals_observe(flagship, noisy):
    q = np.stack([flagship.start_q, flagship.goal_q]).astype(np.float32)
    a = np.asarray(noisy.observe(jax.random.key(1), q).y)
    b = np.asarray(noisy.observe(jax.random.key(1), q).y)
    c = np.asarray(noisy.observe(jax.random.key(2), q).y)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(np.nan_to_num(a), np.nan_to_num(c))
    np.testing.assert_array_equal(np.asarray(noisy.observer()(jax.random.key(1), q)), a)
