"""Many plans in one compiled loop: the round ``vmap``-ed over plan slots, finished slots refilled.

``S`` slots (a power of two, at most ``max_slots``: by default ``CPU_SLOTS`` per device on a CPU,
which vmrrt splits into one JAX device per core (``vmrrt.cpu_devices``), since more slots on a device
only queue on its cores and turn the round's branches into selects; ``ACCELERATOR_SLOTS`` elsewhere) hold one plan each.

One slot a device (a CPU's default) runs no batch program: a thread per device plans the next waiting
problem as a single plan does (``loop.jit_plan`` on that device; ``_device_threads``), so a device whose
plans ran short takes the next problem instead of waiting for the others (2 CPU devices: 5.5-6.6 plans/s
against 4.6-4.8 in ``_plans``' one slot a device, 64 flagship problems at 20 %, alternating runs).

Otherwise one compiled call runs
rounds of every running slot (a finished slot keeps its state) until every problem has finished:
the problems' initial states wait in one device buffer, and after a round the finished slots write
their final states into their problems' rows of it and take the next waiting problems (as batched
GPU planners do; no trip to the host). So a batch costs about the rounds of its plans divided by
``S``, not ``S`` times its slowest plan. A round under ``vmap`` costs about the same for every slot,
running or not, so once no problem waits and at most ``S / NARROW`` slots still hold one, those
finish as a batch of that width of their own (a second compiled call: the program a batch of that
width, or for one slot a single plan, compiles, so it is shared with those): the slowest plans (up to
``max_rounds``) no longer hold all ``S`` slots. The slot axis is sharded over the
local devices (a 1-D mesh) when there are several and they divide ``S``: under ``shard_map`` each
device loops over its own ``S / devices`` slots, the program that one device (a mesh of one) runs
with that many slots.

Shapes: ``S`` slots, ``N`` problem rows (a power of two, a multiple of ``S``); every ``PlannerState`` leaf gets a leading
slot or row axis.
"""

from __future__ import annotations

import functools
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.compile_clock import TRACES, compile_seconds
from vmrrt.model_free.planner.loop import compiled_settings, jit_plan, plan_step
from vmrrt.model_free.planner.proposals import param_vector
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.state import PlannerState, Status
from vmrrt.types import Spec, as_pytree

CPU_SLOTS, ACCELERATOR_SLOTS = 1, 1024  # CPU (per device), flagship at 20 %: 1.00 and 0.99 plans/s in 1 and 8 slots (16 seeds)
REFILL = 64  # finished slots written out and refilled per round at most (more wait a round)
NARROW = 32  # a batch of S slots narrows to S / NARROW slots for its last plans (at least one)
AXIS = "plans"  # the mesh axis of the slots


def default_slots() -> int:
    """Slots of a batch when the caller names none: on a CPU ``CPU_SLOTS`` a device (one JAX device per core,
    ``vmrrt.cpu_devices``, so every core plans), on an accelerator ``ACCELERATOR_SLOTS``."""
    if jax.default_backend() == "cpu":
        return CPU_SLOTS * (1 << (jax.local_device_count().bit_length() - 1))
    return ACCELERATOR_SLOTS


def slot_count(n: int, max_slots: int | None = None) -> int:
    """Slots for ``n`` problems: the power of two at or above ``n``, at most ``max_slots`` (None: ``default_slots()``)."""
    if n < 1:
        raise ValueError(f"a batch needs at least one problem, got {n}")
    m = default_slots() if max_slots is None else int(max_slots)
    if m < 1:
        raise ValueError(f"max_slots must be >= 1, got {max_slots}")
    return min(1 << (n - 1).bit_length(), 1 << (m - 1).bit_length())


def narrow_width(S: int) -> int:
    """The slots a batch of ``S`` narrows to once no problem waits and at most that many still run."""
    return max(1, S // NARROW) if S > 1 else 1


def _narrowed(slots: PlannerState, pid, width: int):
    """The slots that hold a problem (at most ``width`` of them), compacted into ``width`` slots."""
    S = pid.shape[0]
    sel = jnp.nonzero(pid >= 0, size=width, fill_value=S)[0]
    at = jnp.minimum(sel, S - 1)
    return jax.tree.map(lambda a: a[at], slots), jnp.where(sel < S, pid[at], -1)


def _loop(spec: Spec, st: PlannerSettings, slots: PlannerState, pid, nxt, buf: PlannerState, pvec, observer,
          until: int = 0):
    """Rounds of every running slot until every problem of ``buf`` has finished, or (``until`` > 0) until no
    problem waits and at most ``until`` slots hold one; returns ``(slots, pid, nxt, buf)``, ``buf`` with each
    finished problem's final state in its row.

    ``buf`` (N rows) holds the waiting problems' initial states; ``pid`` (S,) the problem each slot holds (-1:
    none). After a round, up to ``R`` finished slots write their state into their problem's row of ``buf`` and
    take the next waiting problems' initial states from it (rows not yet started: never one just written), so
    a batch costs about the rounds of its plans divided by ``S``, with no trip to the host."""
    one = plan_step(spec, st)
    S, N = pid.shape[0], buf.status.shape[0]
    R = min(S, REFILL)

    def step(s):
        return jax.lax.cond(s.status == Status.RUNNING, lambda x: one(x, pvec, observer), lambda x: x, s)

    def swap(c):
        slots, pid, nxt, buf = c
        done = (slots.status != Status.RUNNING) & (pid >= 0)
        sel = jnp.nonzero(done, size=R, fill_value=S)[0]  # (R,) finished slots; S: none
        live = sel < S
        at = jnp.minimum(sel, S - 1)
        buf = jax.tree.map(lambda b, s: b.at[jnp.where(live, pid[at], N)].set(s[at], mode="drop"), buf, slots)
        new = nxt + jnp.cumsum(live) - 1  # the next waiting problems, in slot order
        take = live & (new < N)
        slots = jax.tree.map(lambda s, b: s.at[jnp.where(take, sel, S)].set(b[jnp.minimum(new, N - 1)], mode="drop"),
                             slots, buf)
        pid = pid.at[jnp.where(live, sel, S)].set(jnp.where(take, new, -1), mode="drop")
        return slots, pid, (nxt + jnp.sum(take)).astype(jnp.int32), buf

    def body(c):
        slots, pid, nxt, buf = c
        if S == 1:  # one slot: no vmap, so that the round's branches stay branches (vmap makes a select of each);
            # and no cond over the state (it would copy all of it every round): the slot runs, as a finished plan
            # is written out after the round it ended in; only a padding row (finished, never read back) may
            # take one needless round
            slots = jax.tree.map(lambda a: a[None], one(jax.tree.map(lambda a: a[0], slots), pvec, observer))
        else:
            slots = jax.vmap(step)(slots)
        c = (slots, pid, nxt, buf)
        return jax.lax.cond(jnp.any((slots.status != Status.RUNNING) & (pid >= 0)), swap, lambda c: c, c)

    def going(c):
        held = jnp.sum(c[1] >= 0)
        return (held > 0) & ((c[2] < N) | (held > until))

    return jax.lax.while_loop(going, body, (slots, pid, nxt, buf))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4), donate_argnums=5)
def _plans(spec: Spec, st: PlannerSettings, mesh, per_device: int, until: int, buf: PlannerState, pvec, observer):
    """The problems of ``buf`` planned: ``_loop`` on each device of ``mesh`` over its own slots and its own
    rows of ``buf``, ``per_device`` slots each (``shard_map``: every device loops on its own, with no traffic
    between devices; one device is a mesh of one, so it runs the same program). Returns ``(buf, slots, pid)``;
    with ``until`` > 0 a device stops once no problem of its rows waits and at most ``until`` of its slots
    hold one (``slots`` and ``pid``: those plans, unfinished)."""
    TRACES["plan_batch"] += 1
    P = jax.sharding.PartitionSpec

    def local(b, p, o):
        slots = jax.tree.map(lambda a: a[:per_device], b)  # the first problems of this device's rows
        pid = jnp.arange(per_device, dtype=jnp.int32)  # rows are a multiple of the slots
        nxt = jnp.int32(min(per_device, b.status.shape[0]))
        slots, pid, _, b = _loop(spec, st, slots, pid, nxt, b, p, o, until=until)
        return b, slots, pid

    return jax.shard_map(local, mesh=mesh, in_specs=(P(AXIS), P(), P()), out_specs=P(AXIS),
                         check_vma=False)(buf, pvec, observer)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _gather(mesh, width: int, slots: PlannerState, pid):
    """Each device's slots that hold a problem, compacted into ``width`` rows (``_narrowed``); an empty row is
    marked finished (it plans nothing). Returns ``(rest, rest_pid)``."""
    P = jax.sharding.PartitionSpec

    def local(s, p):
        rest, rpid = _narrowed(s, p, width)
        return rest.replace(status=jnp.where(rpid >= 0, rest.status, jnp.int32(Status.ROUNDS))), rpid

    return jax.shard_map(local, mesh=mesh, in_specs=(P(AXIS), P(AXIS)), out_specs=P(AXIS), check_vma=False)(slots, pid)


@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def _scatter(mesh, buf: PlannerState, rest: PlannerState, rest_pid):
    """``buf`` with each row of ``rest`` written into its problem's row (``rest_pid``; -1: none), per device."""
    P = jax.sharding.PartitionSpec

    def local(b, r, p):
        N = b.status.shape[0]
        return jax.tree.map(lambda x, y: x.at[jnp.where(p >= 0, p, N)].set(y, mode="drop"), b, r)

    return jax.shard_map(local, mesh=mesh, in_specs=(P(AXIS), P(AXIS), P(AXIS)), out_specs=P(AXIS),
                         check_vma=False)(buf, rest, rest_pid)


@jax.jit
def _unstack(rest: PlannerState) -> PlannerState:
    return jax.tree.map(lambda a: a[0], rest)


@jax.jit
def _stack(one: PlannerState) -> PlannerState:
    return jax.tree.map(lambda a: a[None], one)


def _planned(spec: Spec, st: PlannerSettings, mesh, per_device: int, buf: PlannerState, pvec, observer) -> PlannerState:
    """Every problem of ``buf`` planned in ``per_device`` slots a device; a wide batch finishes its last plans
    as a batch of their own, ``narrow_width(per_device)`` slots a device: a round under vmap costs about the
    same for every slot, running or not, and the slowest plans would hold every slot. The narrow phase is
    the program a batch (or, one slot on one device, a single plan: ``loop.jit_plan``) of that width
    compiles, so it is shared with those."""
    narrow = narrow_width(per_device)
    if narrow == per_device:
        return _plans(spec, st, mesh, per_device, 0, buf, pvec, observer)[0]
    buf, slots, pid = _plans(spec, st, mesh, per_device, narrow, buf, pvec, observer)
    rest, rest_pid = _gather(mesh, narrow, slots, pid)
    if mesh.size == 1 and narrow == 1:
        if int(np.asarray(rest_pid)[0]) < 0:  # no plan left
            return buf
        # one plan left: run it as a single plan does (its program, its placement)
        rest = _stack(jit_plan(spec, st, jax.device_put(_unstack(rest), mesh.devices.flat[0]), pvec, observer))
    else:
        rest = _plans(spec, st, mesh, narrow, 0, rest, pvec, observer)[0]
    return _scatter(mesh, buf, rest, rest_pid)


def _mesh(S: int, shard: bool):
    """A 1-D mesh for S slots: every local device when ``shard`` and their count divides S, else the first."""
    devices = jax.local_devices()
    if not shard or S % len(devices):
        devices = devices[:1]
    return jax.sharding.Mesh(np.array(devices), (AXIS,))


def take_rows(states: PlannerState, idx) -> PlannerState:
    """The rows ``idx`` of stacked states (host numpy leaves; PRNG keys stay typed keys); nothing compiles."""
    def take(a):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(np.asarray(jax.random.key_data(a))[idx])
        return np.asarray(a)[idx]

    return jax.tree.map(take, states)


def _device_threads(spec: Spec, st: PlannerSettings, states: PlannerState, n: int, pvec, observer,
                    devices) -> list[PlannerState]:
    """One slot a device: a thread per device plans the next waiting problem as a single plan does
    (``loop.jit_plan``, on that device), so a device that is done takes the next problem wherever the others
    stand (the slots of ``_plans`` keep their rows: a device whose plans ran short would wait for the others).
    Returns every problem's final state, fetched (without the memory), in order."""
    out: list = [None] * n
    nxt, failed, lock, stop = [0], [], threading.Lock(), threading.Event()
    leaves, tree = jax.tree.flatten(states)
    keyed = [jnp.issubdtype(a.dtype, jax.dtypes.prng_key) for a in leaves]
    data = [np.asarray(jax.random.key_data(a) if k else a) for a, k in zip(leaves, keyed)]  # fetched once

    def row(i):  # the i-th problem's initial state (host leaves, the PRNG key a typed key again)
        return jax.tree.unflatten(tree, [jax.random.wrap_key_data(d[i]) if k else d[i] for d, k in zip(data, keyed)])

    def work(device):
        try:
            p, o = jax.device_put((pvec, observer), device)
            while True:
                with lock:
                    i, nxt[0] = nxt[0], nxt[0] + 1
                if i >= n or stop.is_set():
                    return
                final = jit_plan(spec, st, jax.device_put(row(i), device), p, o)
                out[i] = jax.device_get(final.replace(my=None, mv=None, free=None, node_of=None))
        except BaseException as e:  # noqa: BLE001 - re-raised by the caller
            failed.append(e)
            stop.set()

    threads = [threading.Thread(target=work, args=(d,), name=f"vmrrt-plan-{d.id}") for d in devices]
    for t in threads:
        t.start()
    try:
        for t in threads:
            while t.is_alive():  # woken now and then: a signal that the OS gave another thread is handled here
                t.join(0.1)
    except BaseException:  # an interrupt (Ctrl-C): the threads stop after the plan they are on
        stop.set()
        for t in threads:
            t.join()
        raise
    if failed:
        raise failed[0]
    return out


def run_batch(observer, spec: Spec, states: PlannerState, st: PlannerSettings, max_slots: int | None = None,
              shard: bool = True) -> tuple[list[PlannerState], dict]:
    """Every problem's final state (fetched, in order) and timings (s): compile, device, wall.

    ``states``: the problems' initial states, stacked (``loop.initial_states``)."""
    if st.max_time_s is not None:
        raise ValueError("settings.max_time_s needs host mode (plan_with); a batch plans on the device")
    n = int(states.status.shape[0])
    S = slot_count(n, max_slots)
    cst, obs = compiled_settings(st), as_pytree(observer)
    pvec = jnp.asarray(param_vector(st))
    c0 = compile_seconds()
    t0 = time.perf_counter()
    mesh = _mesh(S, shard)
    D = mesh.size
    if S == D:  # one slot a device (a CPU's default): single plans on device threads
        out = _device_threads(spec, cst, states, n, pvec, obs, list(mesh.devices.flat))
        wall = time.perf_counter() - t0
        compile_s = compile_seconds() - c0
        return out, dict(compile_s=compile_s, device_s=wall - compile_s, wall_s=wall, slots=S)
    # a power of two at or above n and the slots (so a multiple of the slots and of the devices): the number of
    # problems within a bucket compiles nothing new; padding rows are finished already
    rows = max(S, 1 << (n - 1).bit_length())
    # device d plans rows d, d + D, ...: interleaved, so that the padding spreads over the devices
    order = np.array([i for d in range(D) for i in range(d, rows, D)])
    buf = take_rows(states, np.where(order < n, order, 0))
    buf = buf.replace(status=np.where(order < n, buf.status, np.int32(Status.ROUNDS)).astype(np.int32))
    buf = jax.device_put(buf, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(AXIS)))
    buf = _planned(spec, cst, mesh, S // D, buf, pvec, obs)
    # what the plans are made of (birrt._result): of the memory only its joint angles (the outlier-labelled
    # samples' are Plan.outlier_q), the readings stay on the device
    fetched = jax.device_get(buf.replace(my=None, mv=None, free=None, node_of=None))
    at = {int(i): k for k, i in enumerate(order)}
    out = [jax.tree.map(lambda a: a[at[i]], fetched) for i in range(n)]
    wall = time.perf_counter() - t0
    compile_s = compile_seconds() - c0
    return out, dict(compile_s=compile_s, device_s=wall - compile_s, wall_s=wall, slots=S)


__all__ = ["run_batch", "take_rows", "slot_count", "default_slots", "CPU_SLOTS", "ACCELERATOR_SLOTS"]
