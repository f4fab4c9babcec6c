"""The flagship property holds for the bundled scene and for generated variants (C MuJoCo ground truth)."""

import jax
import numpy as np
import pytest

from vmrrt.world import scenegen
from vmrrt.world.scenegen import MIN_OCCLUDED_FRACTION, MIN_PATH_MARGIN_PX, check_flagship, direct_servo
from vmrrt.world.truth import Truth

N_VARIANTS = 20


def test_flagship_property(flagship, world):
    report = check_flagship(flagship)
    assert report.keyframes_clear
    assert report.occluded_fraction >= MIN_OCCLUDED_FRACTION, report
    assert report.clear_path_margin_px >= MIN_PATH_MARGIN_PX, report
    # The MJX world agrees with the C check on the direct servo's occlusion.
    c = Truth(flagship)
    path = direct_servo(c, flagship.start_q, c.features(flagship.goal_q)[:4].ravel())
    _, by_obstacle = world.occlusion(path.astype(np.float32))
    mjx_fraction = np.asarray(by_obstacle)[:, :4].any(axis=1).mean()
    assert abs(mjx_fraction - report.occluded_fraction) <= 1.5 / len(path)
    # At both keyframes every target point is delivered by the noise-free camera.
    obs = world.observe(jax.random.key(0), np.stack([flagship.start_q, flagship.goal_q]).astype(np.float32))
    assert np.asarray(obs.visible)[:, :4].all()


def test_free_scene_direct_servo_is_clear(free_scene):
    c = Truth(free_scene)
    path = direct_servo(c, free_scene.start_q, c.features(free_scene.goal_q)[:4].ravel())
    assert all(c.margins(q)[1] > 0 for q in path)


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    directory = tmp_path_factory.mktemp("variants")
    return [scenegen.generate(seed, str(directory)) for seed in range(N_VARIANTS)]


def test_generated_variants_keep_the_property(variants):
    assert len(variants) == N_VARIANTS
    for scene, report in variants:
        assert report.ok, (scene.path, report)
        again = check_flagship(scene)       # the report is reproducible from the written file
        assert again.ok and np.isclose(again.occluded_fraction, report.occluded_fraction)


def test_variants_differ_and_are_seeded(variants, tmp_path):
    starts = np.array([s.start_q for s, _ in variants])
    assert len(np.unique(starts.round(4), axis=0)) == N_VARIANTS
    scene, _ = scenegen.generate(3, str(tmp_path))
    np.testing.assert_allclose(scene.start_q, variants[3][0].start_q)
