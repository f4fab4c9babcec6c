"""The camera that sees pixels: rendered images, a marker tracker, and planning and servoing on them.

Ground truth is the world's: true projections (``World.features``) and visibility by ray casts
(``World.observe(...).visible``: in front, inside the image, not hidden in 3D).
"""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vmrrt
from conftest import FLAGSHIP, around
from vmrrt.model_free.planner import PlannerSettings
from vmrrt.model_free.servo import ServoSettings, rollout
from vmrrt.app.worlds import close_rendered
from vmrrt.model_free.servo_host import host_rollout
from vmrrt.world.grade import Outcome, path_violations
from vmrrt.world.rendered import RenderedCamera, scene_tracker
from vmrrt.world.tracker import Tracker, palette

TRACK_MEDIAN_PX = 1.0     # the bound on the median error of tracked visible points
FALSE_REPORT_RATE = 0.02  # of the reported points, at most this many where the true point is hidden
SUBPIXEL_PX = 0.2         # synthetic discs drawn at 1/16 px: centroids of whole discs land this close


@pytest.fixture(scope="module", autouse=True)
def _close_cameras():
    """The cameras ``vmrrt.plan(camera="rendered")`` kept are closed when this module ends (GL contexts are
    freed here, never by the garbage collector in a later test)."""
    yield
    close_rendered()


@pytest.fixture(scope="module")
def camera(flagship):
    cam = RenderedCamera(flagship)
    yield cam
    cam.close()


def _disc_image(centres, colours, radius=4.0, size=(160, 120)):
    img = np.zeros((size[1], size[0], 3), np.uint8)
    for (u, v), c in zip(centres, colours):
        centre = (int(round((u - 0.5) * 16)), int(round((v - 0.5) * 16)))  # pixel centres at +0.5
        cv2.circle(img, centre, int(radius * 16), tuple(int(255 * x) for x in c), -1, cv2.LINE_AA, shift=4)
    return img


def test_tracker_finds_discs_with_identities_to_subpixel():
    colours = palette(3)
    tracker = Tracker(tuple(colours) + (None,))
    centres = [(30.3, 40.7), (100.55, 20.25), (70.1, 90.9)]
    y = tracker(_disc_image(centres, colours)).reshape(-1, 2)
    np.testing.assert_allclose(y[:3], centres, atol=SUBPIXEL_PX)
    assert np.all(np.isnan(y[3])), "a point without a marker is never reported"
    swapped = tracker(_disc_image(centres[::-1], colours)).reshape(-1, 2)
    np.testing.assert_allclose(swapped[:3], centres[::-1], atol=SUBPIXEL_PX)  # identities follow colours


def test_tracker_reports_no_half_hidden_or_border_cut_marker():
    colours = palette(2)
    tracker = Tracker(tuple(colours))
    img = _disc_image([(40.0, 40.0), (2.0, 60.0)], colours, radius=5.0)
    img[:, 40:] = 0  # the right half of the first disc is covered; the second is cut by the border
    assert np.all(np.isnan(tracker(img)))


def test_tracker_refuses_bad_input():
    with pytest.raises(ValueError, match="closer than"):
        Tracker(((1.0, 0.0, 0.0), (1.0, 0.05, 0.0)))
    with pytest.raises(ValueError, match="RGB image"):
        Tracker(tuple(palette(2)))(np.zeros((10, 10), np.uint8))


def test_scene_without_markers_is_refused(tmp_path, flagship):
    import re, shutil
    shutil.copy(FLAGSHIP.replace("wam_occlusion.xml", "wam.xml"), tmp_path / "wam.xml")
    arm = (tmp_path / "wam.xml").read_text()
    (tmp_path / "wam.xml").write_text(re.sub(r'material name="track_(\d+)"', r'material name="paint_\1"', arm))
    text = open(FLAGSHIP).read().replace('material="track_', 'material="paint_')
    (tmp_path / "scene.xml").write_text(text)
    with pytest.raises(ValueError, match="no target marker materials"):
        scene_tracker(vmrrt.load_scene(tmp_path / "scene.xml"))


def test_tracked_points_against_ground_truth(flagship, world, camera):
    """>= 50 configurations near the keyframes and across the box: errors of visible points, false reports."""
    straight = np.linspace(flagship.start_q, flagship.goal_q, 40).astype(np.float32)  # the box crosses the target
    q = np.concatenate([around(flagship, 30, spread=0.15, seed=1), straight])
    y = camera(None, q).reshape(len(q), -1, 2)
    truth = np.asarray(world.features(q)).reshape(len(q), -1, 2)
    visible = np.asarray(world.observe(jax.random.key(0), q).visible)
    marked = np.array([c is not None for c in camera.tracker.colours])
    found = np.isfinite(y[..., 0])
    err = np.linalg.norm(y - truth, axis=-1)
    good = found & visible
    assert good[:, :4].sum() >= 200 and good[:, 4:].sum() >= 100
    assert np.median(err[good]) <= TRACK_MEDIAN_PX, np.median(err[good])
    hidden = ~visible & marked
    assert hidden[:, :4].sum() >= 10, "the sample must hold target points hidden by the box"
    assert (found & ~visible).sum() <= FALSE_REPORT_RATE * found.sum(), (found & ~visible).sum()
    assert not np.any(found & ~marked)
    assert good[:, :4].sum() >= 0.95 * (visible & marked)[:, :4].sum()  # detection rate of visible target points


def test_rendered_camera_is_never_traced(camera, flagship):
    with pytest.raises(TypeError, match="host mode"):
        jax.jit(lambda q: camera(jax.random.key(0), q))(jnp.asarray(flagship.start_q[None], jnp.float32))
    with pytest.raises(ValueError, match="shape"):
        camera(None, np.zeros((2, 5)))


def test_host_rollout_equals_the_jitted_rollout(flagship):
    """The frame-by-frame servo runs the same control law as the lax.scan rollout."""
    world = vmrrt.World(flagship, noise_px=0.5, outlier_ratio=0.2)
    spec, st = flagship.spec, ServoSettings()
    s0 = np.asarray(world.features(flagship.start_q[None].astype(np.float32)))[0, : spec.ns]
    s1 = np.asarray(world.features(flagship.goal_q[None].astype(np.float32)))[0, : spec.ns]
    J = np.asarray(world.jacobian(np.stack([flagship.start_q, flagship.goal_q]).astype(np.float32)))[:, : spec.ns]
    plan_s, plan_J = jnp.asarray(np.stack([s0, s1])), jnp.asarray(J)
    key = jax.random.key(3)
    obs = world.observer()
    a = jax.jit(lambda k: rollout(obs, spec, st, 60, True, k, flagship.start_q, plan_s, plan_J, 2))(key)
    b = host_rollout(lambda k, q: np.asarray(obs(k, jnp.asarray(q))), spec, st, 60, key, flagship.start_q, plan_s, plan_J, 2)
    assert int(a.stop) == int(b.stop) and int(a.steps) == int(b.steps)
    np.testing.assert_allclose(np.asarray(a.trace.q), b.trace.q, atol=1e-4)


RENDERED_FRAMES, RENDERED_ROUNDS = 1000, 8  # teaching and the prefill (~600 frames) and a few rounds, not a whole plan


def test_planner_runs_on_the_rendered_camera_in_host_mode_within_its_budgets(flagship, world):
    """The rendered camera is a host function: the plan runs in host mode, takes no more frames and rounds than
    its budgets, and either solves with a clean path or names why not. Whether it solves the flagship at a full
    budget is ``experiments/rendered_planner.py``'s measurement (``experiments/results/rendered_planner.json``)."""
    st = PlannerSettings(max_measurements=RENDERED_FRAMES, max_rounds=RENDERED_ROUNDS)
    p = vmrrt.plan(flagship, seed=0, camera="rendered", settings=st)
    assert p.mode == "host" and 0 < p.measurements <= RENDERED_FRAMES, (p.mode, p.measurements)
    assert 1 <= p.rounds <= RENDERED_ROUNDS
    if p.solved:
        assert path_violations(world, p.q, 20) == []
    else:
        assert f"round budget exhausted ({RENDERED_ROUNDS} rounds)" in p.failure_reason, p.failure_reason
        assert "most frequent rejections" in p.failure_reason


def test_direct_servo_on_the_rendered_camera_fails_by_occlusion(flagship):
    r = vmrrt.run(flagship, seed=0, direct=True, camera="rendered", horizon=300)
    assert r.grades.outcome.tolist() == [Outcome.OCCLUSION]


def test_rendered_camera_takes_no_synthetic_noise(flagship):
    with pytest.raises(ValueError, match="tracker"):
        vmrrt.plan(flagship, seed=0, camera="rendered", noise_px=1.0)
    with pytest.raises(ValueError, match="camera must be"):
        vmrrt.plan(flagship, seed=0, camera="webcam")
