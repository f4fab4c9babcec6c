"""Many plans in one compiled loop: the round ``vmap``-ed over plan slots, finished slots refilled.

``S`` slots (a power of two, at most ``max_slots``: by default ``CPU_SLOTS`` on a CPU, where more
slots only queue on its cores, and ``ACCELERATOR_SLOTS`` elsewhere) hold one plan each. One compiled call runs
rounds of every running slot (a finished slot keeps its state) until some slot finishes while
problems wait, or until every slot has finished; the host then swaps the finished slots' states
for the waiting problems' initial states and calls again. So a batch costs about the rounds of
its plans divided by ``S``, not ``S`` times its slowest plan. The slot axis is sharded over the
local devices (a 1-D mesh) when there are several and they divide ``S``: under ``shard_map`` each
device loops over its own ``S / devices`` slots, the program that one device (a mesh of one) runs
with that many slots.

Shapes: ``S`` slots; every ``PlannerState`` leaf gets a leading slot axis.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.compile_clock import TRACES, compile_seconds
from vmrrt.model_free.planner.loop import as_pytree, compiled_settings, plan_step
from vmrrt.model_free.planner.proposals import param_vector
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.state import PlannerState, Status
from vmrrt.types import Spec

CPU_SLOTS, ACCELERATOR_SLOTS = 8, 1024
AXIS = "plans"  # the mesh axis of the slots


def default_slots() -> int:
    return CPU_SLOTS if jax.default_backend() == "cpu" else ACCELERATOR_SLOTS


def slot_count(n: int, max_slots: int | None = None) -> int:
    """Slots for ``n`` problems: the power of two at or above ``n``, at most ``max_slots`` (None: ``default_slots()``)."""
    if n < 1:
        raise ValueError(f"a batch needs at least one problem, got {n}")
    m = default_slots() if max_slots is None else int(max_slots)
    if m < 1:
        raise ValueError(f"max_slots must be >= 1, got {max_slots}")
    return min(1 << (n - 1).bit_length(), 1 << (m - 1).bit_length())


def _loop(spec: Spec, st: PlannerSettings, states: PlannerState, pvec, waiting, observer) -> PlannerState:
    """Rounds of every running slot (a finished one keeps its state) until one finishes while problems
    wait (``waiting``), or all have finished."""
    one = plan_step(spec, st)

    def step(s):
        return jax.lax.cond(s.status == Status.RUNNING, lambda x: one(x, pvec, observer), lambda x: x, s)

    def cond(states):
        running = states.status == Status.RUNNING
        return jnp.where(waiting, jnp.all(running), jnp.any(running))

    return jax.lax.while_loop(cond, jax.vmap(step), states)


@functools.partial(jax.jit, static_argnums=(0, 1, 2), donate_argnums=3)
def _plans(spec: Spec, st: PlannerSettings, mesh, states: PlannerState, pvec, waiting, observer) -> PlannerState:
    """``_loop`` on each device of ``mesh`` over its own slots (``shard_map``: every device loops on its own,
    with no traffic between devices; one device is a mesh of one, so it runs the same program)."""
    TRACES["plan_batch"] += 1
    P = jax.sharding.PartitionSpec
    local = jax.shard_map(lambda s, p, w, o: _loop(spec, st, s, p, w, o), mesh=mesh,
                          in_specs=(P(AXIS), P(), P(), P()), out_specs=P(AXIS), check_vma=False)
    return local(states, pvec, waiting, observer)


@functools.partial(jax.jit, donate_argnums=0)
def _put(states: PlannerState, i, s: PlannerState) -> PlannerState:
    """``states`` with slot ``i`` holding ``s``."""
    return jax.tree.map(lambda a, b: a.at[i].set(b), states, s)


def _mesh(S: int, shard: bool):
    """A 1-D mesh for S slots: every local device when ``shard`` and their count divides S, else the first."""
    devices = jax.local_devices()
    if not shard or S % len(devices):
        devices = devices[:1]
    return jax.sharding.Mesh(np.array(devices), (AXIS,))


def run_batch(observer, spec: Spec, states: list[PlannerState], st: PlannerSettings, max_slots: int | None = None,
              shard: bool = True) -> tuple[list[PlannerState], dict]:
    """Every problem's final state (fetched, in order) and timings (s): compile, device, wall."""
    if st.max_time_s is not None:
        raise ValueError("settings.max_time_s needs host mode (plan_with); a batch plans on the device")
    n = len(states)
    S = slot_count(n, max_slots)
    cst, obs = compiled_settings(st), as_pytree(observer)
    pvec = jnp.asarray(param_vector(st))
    c0 = compile_seconds()
    t0 = time.perf_counter()
    idle = states[0].replace(status=jnp.int32(Status.ROUNDS))  # a padding slot: already finished
    first = list(states[:S]) + [idle] * (S - min(n, S))
    slot_of = list(range(min(n, S))) + [-1] * (S - min(n, S))
    batch = jax.tree.map(lambda *a: jnp.stack(a), *first)
    mesh = _mesh(S, shard)
    batch = jax.device_put(batch, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(AXIS)))
    nxt, out = S, [None] * n
    while True:
        batch = _plans(spec, cst, mesh, batch, pvec, jnp.bool_(nxt < n), obs)
        status = np.asarray(jax.device_get(batch.status))
        done = [i for i in range(S) if slot_of[i] >= 0 and status[i] != Status.RUNNING]
        for i in done:
            out[slot_of[i]] = jax.device_get(jax.tree.map(lambda a: a[i], batch))
            if nxt < n:
                batch = _put(batch, np.int32(i), states[nxt])
                slot_of[i], nxt = nxt, nxt + 1
            else:
                slot_of[i] = -1
        if all(s < 0 for s in slot_of):
            break
    wall = time.perf_counter() - t0
    compile_s = compile_seconds() - c0
    return out, dict(compile_s=compile_s, device_s=wall - compile_s, wall_s=wall, slots=S)


__all__ = ["run_batch", "slot_count", "default_slots", "CPU_SLOTS", "ACCELERATOR_SLOTS"]
