"""The planner's margin from the data: noise measured on repeated (teaching) readings, margin as a multiple of it."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

import vmrrt
from vmrrt.app.worlds import world_for
from vmrrt.model_free.margin import margin_for, repeat_noise
from vmrrt.model_free.teach import teach_consensus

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
