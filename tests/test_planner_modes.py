"""Device mode (the whole plan in one compiled loop) and host mode (rounds driven from Python) plan alike.

Device mode runs when the observer is a JAX function; host mode for any other (a real camera, a
NumPy model): the same jitted round and state, the observer called between rounds.
"""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

import vmrrt
from vmrrt.app.worlds import world_for
from vmrrt.model_free.planner import PlannerSettings, define, plan_with
from vmrrt.model_free.planner.loop import traceable

from test_planner import PIN_SPEC, PIN_TARGET, pinhole_observer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
TARGET = np.asarray(PIN_TARGET, np.float64)


def numpy_pinhole(key, q):
    """``pinhole_observer`` in plain NumPy (float64, its own noise): not traceable, as a real camera."""
    q = np.asarray(q, np.float64)
    yaw, pitch, ext, roll = (q[:, i] for i in range(4))
    r = 1.5 + 0.2 * ext
    pos = np.stack([r * np.sin(0.4 * yaw), r * np.sin(0.3 * pitch), -r * np.cos(0.4 * yaw) * np.cos(0.3 * pitch)], -1)
    rel = TARGET[None] - pos[:, None]
    c, s = np.cos(0.5 * roll)[:, None], np.sin(0.5 * roll)[:, None]
    x, y = c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1]
    z = rel[..., 2]
    rng = np.random.default_rng(int(np.asarray(jax.random.key_data(key)).sum()) % 2**32)
    uv = np.stack([320 + 400 * x / z, 240 - 400 * y / z], -1) + 0.3 * rng.normal(size=x.shape + (2,))
    return uv.reshape(q.shape[0], -1).astype(np.float32)


def test_a_numpy_observer_plans_in_host_mode():
    st = PlannerSettings(max_rounds=150, prefill_centres=24)
    assert not traceable(numpy_pinhole, PIN_SPEC, st) and traceable(pinhole_observer, PIN_SPEC, st)
    start, goal = np.array([-0.6, -0.3, 0.0, -0.4], np.float32), np.array([0.6, 0.4, 0.3, 0.5], np.float32)
    problem = define(jax.random.key(0), numpy_pinhole, PIN_SPEC, start, goal, st)
    p = plan_with(numpy_pinhole, PIN_SPEC, problem.start_y, problem.goal_s, problem.memory, start_q=problem.start_q,
                  goal_q=problem.goal_q, settings=st, seed=0)
    assert p.mode == "host" and p.as_dict()["mode"] == "host"
    assert p.solved, p.failure_reason
    np.testing.assert_allclose(p.q[0], start)
    np.testing.assert_allclose(p.q[-1], goal)
    with pytest.raises(ValueError, match="mode must be"):
        plan_with(numpy_pinhole, PIN_SPEC, problem.start_y, problem.goal_s, problem.memory, start_q=problem.start_q,
                  goal_q=problem.goal_q, settings=st, seed=0, mode="gpu")


@pytest.mark.parametrize("outliers", [0.0, 0.2])
def test_device_mode_equals_host_mode_bit_for_bit(outliers):
    scene = vmrrt.load_scene(FLAGSHIP)
    observer = world_for(scene, 0.5, outliers).observer()
    st = PlannerSettings()
    for seed in range(3):
        problem = define(jax.random.fold_in(jax.random.key(seed), 0), observer, scene.spec, scene.start_q, scene.goal_q, st)
        plans = [plan_with(observer, scene.spec, problem.start_y, problem.goal_s, problem.memory, start_q=problem.start_q,
                           goal_q=problem.goal_q, settings=st, seed=seed, mode=mode) for mode in ("device", "host")]
        dev, host = plans
        assert (dev.mode, host.mode) == ("device", "host")
        assert dev.solved == host.solved and dev.failure_reason == host.failure_reason
        for n in ("rounds", "samples", "measurements", "outliers_detected", "outliers_replaced", "outliers_dropped",
                  "jacobians_replaced", "raw_waypoints"):
            assert getattr(dev, n) == getattr(host, n), n
        for n in ("q", "s", "o", "J", "tree_sizes"):
            np.testing.assert_array_equal(getattr(dev, n), getattr(host, n), err_msg=n)
        for t in ("start", "goal"):
            for k, v in dev.trees[t].items():
                np.testing.assert_array_equal(v, host.trees[t][k], err_msg=f"{t}.{k}")
