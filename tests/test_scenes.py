"""The flagship property holds for the bundled scene and for generated variants (C MuJoCo ground truth)."""

import jax
import numpy as np
import pytest

from vmrrt.model_free.compile_clock import compile_count
from vmrrt.world import scenegen
from vmrrt.world.camera import World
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


def test_variants_share_the_camera_and_measure_their_own_scene(variants, flagship, world):
    """Every variant runs on the flagship's compiled camera (its scene's numbers are arguments), yet measures its own
    target and obstacle: true features and 3D occlusion equal C MuJoCo's for each variant."""
    for scene, _ in variants[:4]:
        w, c, nt = World(scene), Truth(scene), scene.spec.ntarget
        assert w.camera is world.camera
        path = direct_servo(c, scene.start_q, c.features(scene.goal_q)[:nt].ravel())  # it runs behind the obstacle
        q = path[np.linspace(0, len(path) - 1, 64).astype(int)].astype(np.float32)
        uv = np.array([c.features(qi.astype(np.float64)).ravel() for qi in q])
        np.testing.assert_allclose(np.asarray(w.features(q)), uv, atol=0.05)
        hidden = np.array([c.hidden(qi.astype(np.float64))[0] for qi in q])
        assert np.mean(np.asarray(w.occlusion(q)[0]) == hidden) >= 0.99  # rays grazing an edge may round either way
        assert hidden[:, :nt].any(), "the sample must see the variant's obstacle hide a target point"


def test_a_second_variant_compiles_nothing(variants):
    """A variant's plan and direct servo compile nothing once another variant's have run (the planner's smallest
    programs: LS fits, a few rounds; what is compiled does not depend on the settings' values)."""
    from vmrrt import PlannerSettings, plan
    from vmrrt.app.run import run

    tiny = PlannerSettings(estimator="ls", batch=8, fit_slots=8, connect_slots=4, connect_fit_slots=2, shortcut=False,
                           smooth=False, max_rounds=3, memory_capacity=2048, tree_capacity=256, prefill_centres=8)
    counts = []
    for scene, _ in variants[:2]:
        n = compile_count()
        p = plan(scene, seed=0, outlier_ratio=0.1, noise_px=0.5, settings=tiny)
        r = run(scene, seed=0, rollouts=2, direct=True, outlier_ratio=0.1, noise_px=0.5)
        counts.append(compile_count() - n)
        assert p.rounds == 3 or p.solved
        assert r.as_dict()["failure_reasons"] == {"OCCLUSION": 2}  # each variant keeps the flagship property
    assert counts[0] > 0 and counts[1] == 0, counts
