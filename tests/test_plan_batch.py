"""Many plans in one call: ``vmrrt.plan_batch`` / ``plan_batch_with`` (vmap over plan slots, refilled, sharded)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import vmrrt
from vmrrt.model_free.compile_clock import TRACES, compile_count
from vmrrt.model_free.planner import PlannerSettings
from vmrrt.model_free.planner.batch import default_slots, slot_count
from vmrrt.world.grade import path_violations

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGSHIP = os.path.join(ROOT, "scenes", "wam_occlusion.xml")
ST = PlannerSettings()


def _same(a, b):
    assert a.solved == b.solved and a.rounds == b.rounds and a.samples == b.samples and a.measurements == b.measurements
    for n in ("q", "s", "o", "J", "tree_sizes", "outlier_q"):
        np.testing.assert_array_equal(getattr(a, n), getattr(b, n), err_msg=n)


def test_slot_count_buckets():
    assert [slot_count(n, 64) for n in (1, 2, 3, 8, 9, 30, 64, 65, 1000)] == [1, 2, 4, 8, 16, 32, 64, 64, 64]
    assert slot_count(100, max_slots=16) == 16 and slot_count(100) == default_slots()
    with pytest.raises(ValueError, match="at least one"):
        slot_count(0)


def test_narrowing_keeps_every_held_slot_in_order():
    import jax.numpy as jnp

    from vmrrt.model_free.planner.batch import _narrowed, narrow_width
    assert [narrow_width(S) for S in (1, 2, 4, 32, 64, 1024)] == [1, 1, 1, 1, 2, 32]
    slots = {"q": jnp.arange(8.0)[:, None] * jnp.ones((8, 3)), "n": jnp.arange(8)}
    pid = jnp.array([-1, 5, -1, -1, 2, -1, 7, -1], jnp.int32)
    narrow, npid = _narrowed(slots, pid, 4)
    assert npid.tolist() == [5, 2, 7, -1]  # the held slots first, in slot order; -1: an empty slot
    assert narrow["n"][:3].tolist() == [1, 4, 6] and narrow["q"].shape == (4, 3)
    assert _narrowed(slots, pid, 2)[1].tolist() == [5, 2]  # the caller narrows only once at most `width` are held


def test_plan_batch_plans_each_seed_against_ground_truth_and_repeats_itself():
    """In 4 vmapped slots (finished ones refilled; a CPU's default is one slot without vmap, which the
    statistical tests' batches cover)."""
    scene = vmrrt.load_scene(FLAGSHIP)
    plans = vmrrt.plan_batch(scene, seeds=range(8), outlier_ratio=0.2, noise_px=0.5, settings=ST, max_slots=4)
    assert [p.seed for p in plans] == list(range(8)) and all(p.mode == "device" for p in plans)
    assert sum(p.solved for p in plans) >= 7, [p.failure_reason for p in plans]
    grader = vmrrt.World(scene)
    for p in plans:
        if p.solved:
            assert path_violations(grader, p.q, 20) == [], p.seed
        assert p.batch_time_s > 0 and p.plan_time_s == pytest.approx(p.batch_time_s / 8)
        assert p.outlier_q.shape == (p.outliers_detected, 4) and p.outliers_detected > 0  # 20 % outliers: some labelled
    again = vmrrt.plan_batch(scene, seeds=range(8), outlier_ratio=0.2, noise_px=0.5, settings=ST, max_slots=4)
    for a, b in zip(plans, again):
        _same(a, b)
    # a seed planned alone in a batch of one: its rounds are its own, not the batch's
    assert len({p.rounds for p in plans}) > 1
    # the outlier ratio, the noise, the seeds and the number of problems within a bucket are values:
    # nothing compiles again
    traces, n_compiled = dict(TRACES), compile_count()
    vmrrt.plan_batch(scene, seeds=range(10, 17), outlier_ratio=0.3, noise_px=0.7, settings=ST.replace(max_rounds=3),
                     max_slots=4)
    assert dict(TRACES) == traces and compile_count() == n_compiled


SHARDED = """
import json, sys
import jax
import numpy as np
import vmrrt
from vmrrt.app.simulate import plan_problem
from vmrrt.app.worlds import world_for
from vmrrt.model_free.planner import PlannerSettings, plan_batch_with
from vmrrt.world.grade import path_violations
assert jax.local_device_count() == 4, jax.devices()
scene = vmrrt.load_scene(sys.argv[1])
st = PlannerSettings()
obs = world_for(scene, 0.5, 0.2).observer()
problems = [plan_problem(scene, obs, seed, st) for seed in range(8)]
a = plan_batch_with(obs, scene.spec, problems, settings=st, max_slots=4, shard=True)  # one slot on each of 4 devices
again = plan_batch_with(obs, scene.spec, problems, settings=st, max_slots=4, shard=True)
alone = plan_batch_with(obs, scene.spec, problems, settings=st, max_slots=1)  # one slot on the first device
same = lambda x, y: (x.rounds == y.rounds and np.array_equal(x.q, y.q) and  # noqa: E731
                     np.array_equal(x.trees["start"]["q"], y.trees["start"]["q"]) and np.array_equal(x.trees["goal"]["J"], y.trees["goal"]["J"]))
grader = vmrrt.World(scene)
print(json.dumps(dict(repeats=all(same(x, y) for x, y in zip(a, again)), sharded_solved=[x.solved for x in a],
                      one_device=all(same(x, y) for x, y in zip(a, alone)),
                      violations=[len(path_violations(grader, x.q, 20)) if x.solved else -1 for x in a],
                      rounds=[x.rounds for x in a])))
"""


def test_the_sharded_batch_on_4_cpu_devices_plans_every_problem_and_equals_one_device():
    """One slot on each of 4 (fake CPU) devices: every plan solved and clean in ground truth, the same call
    twice identical, and identical to the batch in one slot on one device (each device thread runs the
    single plan's program, whichever device takes a problem)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", SHARDED, FLAGSHIP], capture_output=True, text=True, env=env,
                       timeout=1800)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print("sharded batch on 4 CPU devices:", out)
    assert out["repeats"] and out["one_device"], out
    assert all(out["sharded_solved"]), out
    assert out["violations"] == [0] * 8, out


def test_a_device_thread_that_fails_raises_in_the_caller(monkeypatch):
    """One slot a device plans on device threads: an error in one reaches the caller (no plan goes missing)."""
    from vmrrt.model_free.planner import batch

    def broken(*args):
        raise RuntimeError("the device program failed")

    monkeypatch.setattr(batch, "jit_plan", broken)
    with pytest.raises(RuntimeError, match="the device program failed"):
        vmrrt.plan_batch(vmrrt.load_scene(FLAGSHIP), seeds=range(3), settings=ST, max_slots=1)

