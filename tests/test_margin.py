"""The planner's margin from the data: noise measured on repeated (teaching) readings, margin as a multiple of it;
the keyframes re-read as often as that noise asks for (``teach_refined``)."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

import vmrrt
from vmrrt.app.worlds import world_for
from vmrrt.model_free.margin import margin_for, repeat_noise
from vmrrt.model_free.planner.problem import define
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.teach import readings_for, teach_consensus, teach_refined

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")


@pytest.mark.parametrize("noise_px", [0.5, 2.0, 3.0])
def test_repeat_noise_matches_the_world_at_40_percent_outliers(noise_px):
    """The teaching readings of start and goal (5 each, re-taken where they disagree) give σ within 25 %."""
    scene = vmrrt.load_scene(FLAGSHIP)
    obs = world_for(scene, noise_px, 0.4).observer()
    ends = np.stack([scene.start_q, scene.goal_q]).astype(np.float32)
    for seed in range(4):
        _, tq, ty = teach_consensus(jax.random.PRNGKey(seed), obs, ends, 5, pad_to=64)
        est = repeat_noise(tq, ty)
        assert abs(est / noise_px - 1.0) <= 0.25, (noise_px, seed, est)


def test_repeat_noise_ignores_unrepeated_rows_and_gross_outliers():
    rng = np.random.default_rng(0)
    q = np.repeat(rng.normal(size=(3, 4)), 6, axis=0)  # 3 configurations read 6 times
    y = np.repeat(rng.uniform(0, 600, (3, 24)), 6, axis=0) + rng.normal(0, 1.5, (18, 24))
    bad = rng.uniform(size=y.shape) < 0.2
    y[bad] = rng.uniform(0, 640, bad.sum())  # 20 % of coordinates random pixels
    y[rng.uniform(size=y.shape) < 0.1] = np.nan  # and some not delivered
    q_all = np.concatenate([q, rng.normal(size=(50, 4))])  # exploration rows: each read once
    y_all = np.concatenate([y, rng.uniform(0, 640, (50, 24))])
    assert abs(repeat_noise(q_all, y_all) / 1.5 - 1.0) <= 0.15
    assert np.isnan(repeat_noise(rng.normal(size=(10, 4)), rng.normal(size=(10, 24))))  # nothing read twice


def test_margin_for_has_todays_margin_as_floor():
    assert margin_for(0.5, 10.0) == 10.0
    assert margin_for(3.0, 10.0) == pytest.approx(21.0)
    assert margin_for(1.0, 10.0, 6.0, 6.0) == pytest.approx(12.0)
    assert margin_for(float("nan"), 10.0) == 10.0
    with pytest.raises(ValueError, match="floor_px"):
        margin_for(1.0, -1.0)
    with pytest.raises(ValueError, match=r"q \(N, nq\)"):
        repeat_noise(np.zeros((3, 4)), np.zeros((2, 24)))


def test_readings_for_asks_for_the_readings_a_precision_needs():
    assert readings_for(2.0, 0.25, 256) == 64
    assert readings_for(0.5, 0.25, 256) == 4  # fewer than the 5 teaching readings: no refinement
    assert readings_for(3.0, 0.25, 100) == 100
    assert readings_for(float("nan"), 0.25, 256) == 0
    with pytest.raises(ValueError, match="precision_px"):
        readings_for(1.0, 0.0, 256)


def _trimmed_reference(Y, centre, radius, passes):
    """Per point, loop by loop in float64: the mean of the readings within ``radius`` of the estimate."""
    out = np.array(centre, np.float64)
    for i in range(Y.shape[1]):
        c = out[i].copy()
        for _ in range(passes):
            d = np.linalg.norm(Y[:, i] - c, axis=1)
            kept = Y[np.isfinite(d) & (d <= radius), i]
            c = kept.mean(axis=0) if 2 * len(kept) > len(Y) else centre[i]
        out[i] = c
    return out


def test_teach_refined_equals_a_loop_reference_and_rejects_outliers():
    rng = np.random.default_rng(1)
    truth = rng.uniform(50, 600, 24)
    calls = []

    def observer(key, q):
        calls.append(q.shape[0])
        n = q.shape[0]
        y = truth + rng.normal(0, 2.0, (n, 24))
        bad = rng.uniform(size=(n, 24)) < 0.2
        y[bad] = rng.uniform(0, 640, bad.sum())  # random pixels
        y[:, 22:][rng.uniform(size=n) < 0.7] = np.nan  # the last point mostly missing
        return y.astype(np.float32)

    taught = (truth + rng.normal(0, 1.0, 24))[None]
    out, taken = teach_refined(jax.random.key(0), observer, np.zeros((1, 4)), taught, 2.0, 100, pad_to=64)
    assert taken == 100 and calls == [64, 64]  # fixed-size observer calls
    # the same readings again, for the reference
    rng = np.random.default_rng(1)
    rng.uniform(50, 600, 24), rng.normal(0, 1.0, 24)
    Y = np.concatenate([observer(None, np.zeros((64, 4))) for _ in range(2)])[:100].astype(np.float64).reshape(100, 12, 2)
    ref = _trimmed_reference(Y, taught.reshape(12, 2), 8.0, 3)
    np.testing.assert_allclose(out.reshape(12, 2), ref, atol=1e-3)
    err = np.linalg.norm(out.reshape(12, 2) - truth.reshape(12, 2), axis=1)
    assert np.all(err[:11] < 1.0), err  # 20 % random pixels trimmed away: ~80 clean readings of 2 px, s.e. 0.22 px
    np.testing.assert_array_equal(out[0, 22:], taught[0, 22:].astype(np.float32))  # too few readings: kept as taught


def test_goal_image_taught_to_the_precision_the_noise_asks_for():
    """At 2 px noise and 20 % outliers the planner's taught goal image lies within 1 px of the true one at every point
    (5 consensus readings alone: 2-4 px off); at 0.5 px nothing is re-read."""
    scene = vmrrt.load_scene(FLAGSHIP)
    truth = np.asarray(vmrrt.World(scene).features(jax.numpy.asarray(scene.goal_q, jax.numpy.float32)[None]))[0, :8]
    st = PlannerSettings()
    for noise in (0.5, 2.0):
        obs = world_for(scene, noise, 0.2).observer()
        for seed in range(3):
            pr = define(jax.random.key(seed), obs, scene.spec, scene.start_q, scene.goal_q, st)
            five = define(jax.random.key(seed), obs, scene.spec, scene.start_q, scene.goal_q,
                          st.replace(teach_precision_px=1e9))  # the consensus of the teaching readings alone
            err = np.linalg.norm((pr.goal_s - truth).reshape(4, 2), axis=1)
            if noise == 2.0:
                assert err.max() < 1.0, (seed, err)
                assert pr.measurements - five.measurements >= 2 * 30, (seed, pr.measurements, five.measurements)
            else:
                np.testing.assert_array_equal(pr.goal_s, five.goal_s)
                assert pr.measurements == five.measurements
