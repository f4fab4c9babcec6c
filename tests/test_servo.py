"""UVS rollout: float64 reference, gain-predicted convergence, baselines, lost points, batching, compilation."""

from __future__ import annotations

import collections
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vmrrt import load_scene, World
from vmrrt.model_free import servo
from vmrrt.model_free.compile_clock import TRACES
from vmrrt.world.grade import Outcome, grade
from vmrrt.app.run import direct_inputs, rollout_keys, run
from vmrrt.app.worlds import world_for

import reference_servo

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
T_LONG, T_SHORT = 400, 60
NOISE, OUTLIERS = 0.5, 0.2
_Q_TOL = 2e-3  # rad; float32 kernel vs float64 reference over 60 closed-loop steps (readings at float32 q), through the
               # Kalman tracks, the noise estimate and the scaled gates; seen: 1.7e-4
_VMAP_TOL = 5e-3  # rad; batched and single programs differ in float32 rounding (1e-6: XLA vectorises a batch of 30
                  # and a batch of 1 differently), which the closed loop (Broyden, gate) grows over 60 steps; seen: 2.3e-3
_NOISE_RTOL = 2e-2  # the noise estimate, float32 vs float64: a median of |second differences| whose Ĵ (q_t − 2 q_{t−1} + q_{t−2})
                    # term follows q (≤ 2e-4 rad apart); seen: 0.6 %
_ERR_TOL = 0.02  # px; the largest track error to the waypoint, same cause; seen: 1e-3
SEEDS = np.arange(30)


def _path(name):
    return os.path.join(ROOT, "scenes", f"{name}.xml")


@pytest.fixture(scope="module")
def free():
    return world_for(_path("wam_free"), NOISE, OUTLIERS)


@pytest.fixture(scope="module")
def settings():
    return servo.ServoSettings()


@pytest.fixture(scope="module")
def free_direct():
    """Direct UVS on the scene without obstacle, seeds 0-29 in one call (shared with test_servo_run)."""
    return run(_path("wam_free"), seed=0, rollouts=len(SEEDS), noise_px=NOISE, outlier_ratio=OUTLIERS, direct=True, horizon=T_LONG)


@pytest.fixture(scope="module")
def short_fn(free, settings):
    return servo.make_rollout(free.observer(), free.spec, settings, T_SHORT)


def _stand_in_plan(world, n=3):
    """A hand-made plan: joint waypoints between start and goal, features and Jacobians from the world."""
    scene = world.scene
    q = np.linspace(scene.start_q, scene.goal_q, n).astype(np.float32)
    y = np.asarray(world.features(jnp.asarray(q)))
    J = np.asarray(world.jacobian(jnp.asarray(q)))
    return q, y[:, : scene.spec.ns], J[:, : scene.spec.ns]


def test_rollout_matches_float64_reference(free, settings, short_fn):
    """Same readings (noise, 20 % outliers, the kernel's recorded ones) -> same law in float64."""
    q, s, J = _stand_in_plan(free, 3)
    for seed in (3, 11):
        key = jax.random.PRNGKey(seed)
        r = short_fn(key[None], jnp.asarray(q[:1]), jnp.asarray(s[None]), jnp.asarray(J[None]), jnp.array([3]))
        ref = reference_servo.rollout(np.asarray(r.trace.s[0]), free.spec, settings, q[0], s, J, 3)
        live = ~np.asarray(r.trace.done[0])
        np.testing.assert_allclose(np.asarray(r.trace.q[0]), ref["q"], atol=_Q_TOL)
        np.testing.assert_array_equal(np.asarray(r.trace.trusted[0])[live], ref["trusted"][live])
        np.testing.assert_array_equal(np.asarray(r.trace.wp[0])[live], ref["wp"][live])
        np.testing.assert_allclose(np.asarray(r.trace.noise[0]), ref["noise"], rtol=_NOISE_RTOL, atol=1e-6)
        np.testing.assert_allclose(np.asarray(r.trace.error[0])[live], ref["error"][live], atol=_ERR_TOL)
        assert int(r.stop[0]) == ref["stop"] and int(r.steps[0]) == ref["steps"]
        assert ref["wp"].max() >= 2  # the case switches waypoints
        assert not ref["trusted"].all()  # and rejects outliers
        assert (ref["noise"] > 0).sum() > T_SHORT // 2  # and measures its noise (so the scaled gates act)


def test_joint_term_matches_float64_reference(free, settings, short_fn):
    """With the plan's joint waypoints the step adds the pull β (q_k − q); same law in float64, and it matters."""
    q, s, J = _stand_in_plan(free, 3)
    pq = (q + np.array([0.0, 0.04, -0.04, 0.0], np.float32)).astype(np.float32)  # joints slightly off the image's
    key = jax.random.PRNGKey(5)
    args = (key[None], jnp.asarray(q[:1]), jnp.asarray(s[None]), jnp.asarray(J[None]), jnp.array([3]))
    r = short_fn(*args, jnp.asarray(pq[None]))
    ref = reference_servo.rollout(np.asarray(r.trace.s[0]), free.spec, settings, q[0], s, J, 3, plan_q=pq)
    np.testing.assert_allclose(np.asarray(r.trace.q[0]), ref["q"], atol=_Q_TOL)
    assert int(r.stop[0]) == ref["stop"] and int(r.steps[0]) == ref["steps"]
    image_only = short_fn(*args)
    assert np.abs(np.asarray(image_only.trace.q[0]) - np.asarray(r.trace.q[0])).max() > 3 * _Q_TOL


@pytest.mark.parametrize("noise_px", [0.5, 1.0, 2.0, 3.0])
def test_noise_estimate_matches_the_world(settings, noise_px):
    """The servo is never told the camera's noise: its estimate σ̂ after 80 steps (20 % outliers) is within 25 % of it."""
    world = world_for(_path("wam_free"), noise_px, OUTLIERS)
    q, s, J = _stand_in_plan(world, 3)
    B = 8
    f = servo.make_rollout(world.observer(), world.spec, settings, 80, record=False, shared_plan=True)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(B))
    r = f(keys, jnp.tile(jnp.asarray(q[:1]), (B, 1)), jnp.asarray(s), jnp.asarray(J), jnp.int32(3))
    est = np.asarray(r.noise)
    assert np.all(np.abs(est / noise_px - 1.0) <= 0.25), (noise_px, np.round(est, 3))


@pytest.fixture(scope="module")
def test_fn(free, settings):
    """One cheap test camera (true projection, no rays): clean for J1 >= start - 0.02, outlier bursts
    (30 % of readings all random pixels) below, nothing delivered below start - 0.1."""
    scene = free.scene
    w, h = scene.spec.image_size
    j1 = float(scene.start_q[0])

    def observer(key, q):
        y = free.features(q)
        k1, k2 = jax.random.split(key)
        burst = (jax.random.uniform(k1, (q.shape[0], 1)) < 0.3) & (q[:, :1] < j1 - 0.02)
        junk = jax.random.uniform(k2, y.shape) * jnp.tile(jnp.array([w, h], y.dtype), y.shape[1] // 2)
        return jnp.where(q[:, :1] < j1 - 0.1, jnp.nan, jnp.where(burst, junk, y))

    st = servo.ServoSettings(gain=0.3, goal_tol_px=0.5, settle_steps=1, secant_step=1e9, max_step=1.0)
    return servo.make_rollout(observer, scene.spec, st, T_SHORT), st


def test_true_jacobian_converges_at_the_gain_rate(free, test_fn):
    """Noise-free, Ĵ = true Jacobian (no Broyden): e_t = (1 − λ)^t e_0 predicts the step count."""
    f, st = test_fn
    scene = free.scene
    q0 = np.asarray(scene.start_q, np.float32)
    q1 = (q0 + np.array([0.03, -0.02, 0.02, 0.03])).astype(np.float32)
    qs = jnp.asarray(np.stack([q0, q1]))
    y, J = np.asarray(free.features(qs))[:, : scene.spec.ns], np.asarray(free.jacobian(qs))[:, : scene.spec.ns]
    plan_s, plan_J = np.stack([y[0], y[1]]), np.stack([J[0], J[0]])
    r = f(jax.random.PRNGKey(0)[None], qs[:1], jnp.asarray(plan_s[None]), jnp.asarray(plan_J[None]), jnp.array([2]))
    e0 = np.linalg.norm((y[0] - y[1]).reshape(-1, 2), axis=1).max()
    predicted = int(np.ceil(np.log(st.goal_tol_px / e0) / np.log(1 - st.gain)))
    assert int(r.stop[0]) == servo.Stop.GOAL
    assert abs(int(r.steps[0]) - predicted) <= 1, (int(r.steps[0]), predicted, e0)
    final = np.asarray(free.features(r.q))[0, : scene.spec.ns]
    assert np.linalg.norm((final - y[1]).reshape(-1, 2), axis=1).max() <= 0.5


def test_lost_points_and_outlier_bursts_end_with_a_reason(free, test_fn):
    """Servoing towards −J1 runs into outlier bursts, then loses every point: LOST, never NaN."""
    f, _ = test_fn
    q, s, J = _stand_in_plan(free, 3)
    for seed in range(3):
        r = f(jax.random.PRNGKey(seed)[None], jnp.asarray(q[:1]), jnp.asarray(s[None]), jnp.asarray(J[None]), jnp.array([3]))
        assert np.all(np.isfinite(np.asarray(r.trace.q)))
        assert int(r.stop[0]) == servo.Stop.LOST
        assert not np.asarray(r.trace.trusted[0, 1:]).all()
        g = grade(free, np.asarray(r.trace.q), np.asarray(r.stop), np.asarray(r.steps))
        assert g.outcome[0] == Outcome.LOST


def test_direct_uvs_succeeds_without_obstacle(free_direct):
    g = free_direct.grades
    assert g.success.sum() >= 28, collections.Counter(Outcome(o).name for o in g.outcome)
    assert np.all(np.isfinite(free_direct.trajectories.q))


def test_direct_uvs_fails_by_occlusion_on_flagship():
    res = run(_path("wam_occlusion"), seed=0, rollouts=len(SEEDS), noise_px=NOISE, outlier_ratio=OUTLIERS, direct=True,
              horizon=T_LONG)
    g = res.grades
    assert (g.outcome == Outcome.OCCLUSION).sum() >= 27, collections.Counter(Outcome(o).name for o in g.outcome)
    assert np.all(np.isfinite(res.trajectories.q))


def test_vmap_equals_single_rollouts(free, free_direct, short_fn):
    ps, pJ = direct_inputs(free, rollout_keys(0, len(SEEDS)))
    q = free_direct.trajectories.q
    for i in (0, 17):
        key = jax.random.PRNGKey(int(SEEDS[i]))
        one = short_fn(key[None], jnp.asarray(q[i : i + 1, 0]), ps[i : i + 1], pJ[i : i + 1], jnp.array([2]))
        np.testing.assert_allclose(np.asarray(one.trace.q[0, :10]), q[i, :10], atol=1e-4)
        np.testing.assert_allclose(np.asarray(one.trace.q[0]), q[i, : T_SHORT + 1], atol=_VMAP_TOL)
        np.testing.assert_array_equal(np.asarray(one.trace.trusted[0]), free_direct.trajectories.trusted[i, :T_SHORT])


def _warm_free_direct(seed: int = 99):
    """One direct run on the free scene: its programs compiled in this test (the mapping guard of
    ``tests/conftest.py`` may have dropped the fixture's before it)."""
    return run(_path("wam_free"), seed=seed, rollouts=len(SEEDS), noise_px=NOISE, outlier_ratio=OUTLIERS, direct=True,
               horizon=T_LONG)


def test_no_recompilation_across_calls_of_one_shape(free_direct):
    _warm_free_direct()
    before = TRACES["rollout"]
    for seed in (100, 200):
        run(_path("wam_free"), seed=seed, rollouts=len(SEEDS), noise_px=NOISE, outlier_ratio=OUTLIERS, direct=True,
            horizon=T_LONG)
    assert TRACES["rollout"] == before


def test_run_on_a_scene_loaded_again_does_not_recompile(free_direct):
    """Compiled rollouts, baseline inputs and grading are keyed on the scene's content, not the Scene object."""
    _warm_free_direct()
    before = collections.Counter(TRACES)
    scene = load_scene(_path("wam_free"))  # a second Scene object of the same file
    assert world_for(scene, NOISE, OUTLIERS) is world_for(_path("wam_free"), NOISE, OUTLIERS)
    res = run(scene, seed=7, rollouts=len(SEEDS), noise_px=NOISE, outlier_ratio=OUTLIERS, direct=True, horizon=T_LONG)
    assert res.executed == len(SEEDS)
    assert before["rollout"] >= 1 and before["direct"] >= 1 and before["truth"] >= 1
    assert TRACES == before, TRACES - before


def test_bad_input_raises():
    with pytest.raises(ValueError, match="gain"):
        servo.ServoSettings(gain=0.0)
    with pytest.raises(ValueError, match="NaN"):
        servo.pad_plan(np.full((2, 8), np.nan), np.zeros((2, 8, 4)))
    with pytest.raises(ValueError, match="K >= 1"):
        servo.pad_plan(np.zeros((2, 8)), np.zeros((3, 8, 4)))


def test_path_violations_names_what_a_path_breaks(flagship_path=None):
    """The dense re-check: a straight joint path across the box is occluded; the keyframes alone are clean."""
    from vmrrt.world.grade import path_violations
    scene = load_scene(_path("wam_occlusion"))
    world = World(scene)
    assert path_violations(world, np.stack([scene.start_q])) == []
    assert "OCCLUSION" in path_violations(world, np.stack([scene.start_q, scene.goal_q]), 40)
    lo, _ = scene.spec.limits
    below = np.array(scene.start_q, np.float32)
    below[0] = lo[0] - 0.1
    assert "JOINT_LIMIT" in path_violations(world, np.stack([scene.start_q, below]))
