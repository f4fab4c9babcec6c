"""A whole plan: the initial state, then rounds until the plan ends, in device mode or host mode.

Device mode (a JAX observer, as the simulated world's ``observer()``): the rounds, the exploration
through the observer and the path re-check run inside one ``lax.while_loop``, one compiled call.
Host mode (an observer that is not JAX, e.g. a real camera): the same jitted round and the same
state, driven by a Python loop that calls the observer between rounds. For a traceable observer
the two give the same plan, bit for bit on CPU.

The initial state (``initial_state``) is made on the host from the problem: the roots' robust
Jacobians, the goal's obstacle readings, the start and goal checks, the prefill's free rows.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.compile_clock import TRACES, compile_seconds
from vmrrt.model_free.estimate import estimate_jacobians
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.planner.proposals import param_vector
from vmrrt.model_free.planner.rounds import explore_rows, make_absorb, make_round
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.state import GOAL_ROW, N_REASONS, START_ROW, PlannerState, Stat, Status
from vmrrt.model_free.teach import consensus
from vmrrt.model_free.validity import check_points
from vmrrt.types import Reason, Spec

PATH_SLOTS = 256  # waypoints of a connected path at most (a longer one ends the plan: Status.PATH_TOO_LONG)
FREE_CHUNK = 256  # memory rows per check_points call when the prefill's free rows are marked


def validate_inputs(spec, start_y, goal_s, memory, start_q, goal_q, st: PlannerSettings):
    """The problem's arrays as float32, or ValueError naming what is wrong."""
    if not isinstance(spec, Spec):
        raise ValueError(f"spec must be a vmrrt Spec, got {type(spec).__name__}")
    if not isinstance(memory, Memory):
        raise ValueError(f"memory must be a vmrrt Memory, got {type(memory).__name__}")
    arrs = {}
    for name, x, shape in (("start_y", start_y, (spec.ny,)), ("goal_s", goal_s, (spec.ns,)),
                           ("start_q", start_q, (spec.nq,)), ("goal_q", goal_q, (spec.nq,))):
        a = np.asarray(x, np.float32)
        if a.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
        arrs[name] = a
    for name in ("start_q", "goal_q"):
        if not np.all(np.isfinite(arrs[name])):
            raise ValueError(f"{name} contains NaN or inf joint angles: {arrs[name].tolist()}")
    if not np.all(np.isfinite(arrs["start_y"][: spec.ns])):
        raise ValueError("start_y has NaN target readings (the target is not seen at the start): "
                         f"{arrs['start_y'][: spec.ns].tolist()}")
    if not np.all(np.isfinite(arrs["goal_s"])):
        raise ValueError(f"goal_s has NaN readings (the goal image must show every target point): {arrs['goal_s'].tolist()}")
    if memory.nq != spec.nq or memory.ny != spec.ny:
        raise ValueError(f"memory holds nq={memory.nq}, ny={memory.ny} but the spec has nq={spec.nq}, ny={spec.ny}")
    count, cap = int(memory.count), st.memory_capacity
    if count > cap:
        raise ValueError(f"memory holds {count} samples, more than settings.memory_capacity={cap}")
    if st.k < spec.nq + 1:
        raise ValueError(f"settings.k = {st.k} neighbours cannot fit a Jacobian of {spec.nq} joints: k must be >= nq + 1 = {spec.nq + 1}")
    if count < st.k:
        raise ValueError(f"memory holds {count} samples; the planner needs at least k={st.k} (prefill it by exploration)")
    return arrs["start_y"], arrs["goal_s"], arrs["start_q"], arrs["goal_q"]


def _invalid_message(which: str, pv, i: int, q) -> str:
    return (f"{which} is invalid ({Reason.describe(int(pv.reasons[i]))}): joint margin {float(pv.joint_margin[i]):.3f} rad, "
            f"FOV margin {float(pv.fov_margin[i]):.1f} px, occlusion margin {float(pv.occlusion_margin[i]):.1f} px, "
            f"sigma_min {float(pv.singular_margin[i]):.2f} at q={np.round(np.asarray(q), 4).tolist()}")


def initial_state(spec: Spec, start_y, goal_s, memory: Memory, *, start_q, goal_q, settings: PlannerSettings,
                  key: jax.Array, measurements: int = 0, exploratory_motions: int = 0) -> PlannerState:
    """The state before the first round (host numpy, then one transfer); ValueError for a bad problem."""
    st = settings
    start_y, goal_s, start_q, goal_q = validate_inputs(spec, start_y, goal_s, memory, start_q, goal_q, st)
    count, cap, T = int(memory.count), st.memory_capacity, st.tree_capacity
    mq = np.zeros((cap, spec.nq), np.float32)
    my = np.full((cap, spec.ny), np.nan, np.float32)
    mv = np.zeros(cap, bool)
    mq[:count], my[:count], mv[:count] = (np.asarray(a)[:count] for a in (memory.q, memory.y, memory.valid))
    dmem = Memory(q=jnp.asarray(mq), y=jnp.asarray(my), valid=jnp.asarray(mv), count=jnp.int32(count), capacity=cap,
                  nq=spec.nq, ny=spec.ny)
    key, k_init = jax.random.split(key)
    # roots: start (taught reading) and goal (taught target, obstacle predicted by the robust fit); the
    # roots' neighbourhoods hold every teaching reading at the keyframe itself (5 or more at one
    # configuration): twice k neighbours keep the exploration around it in the fit
    ends_q = np.stack([start_q, goal_q])
    goal_y0 = np.concatenate([goal_s, np.full(spec.no, np.nan, np.float32)])
    est = estimate_jacobians(dmem, ends_q, np.stack([start_y, goal_y0]), k=2 * st.k, estimator=st.estimator,
                             radius=st.fit_radius, key=k_init, n_subsets=st.n_subsets, n_iter=st.n_iter)
    J_ends, y_pred = np.asarray(est.J), np.asarray(est.y_pred)
    # obstacle readings at the goal: the consensus of the readings taken there (teaching), else the fit
    at_goal = mv[:count] & (np.linalg.norm(mq[:count] - goal_q, axis=1) < 1e-6)
    goal_o = y_pred[1, spec.ns:]
    if at_goal.sum() >= 3 and spec.nobstacle > 0:
        goal_o = consensus(my[:count][at_goal, spec.ns:], int(at_goal.sum()), st.teach_agree_px)[0]
    ends_y = np.stack([start_y, np.concatenate([goal_s, goal_o]).astype(np.float32)])
    pv = check_points(spec, ends_q, ends_y, J=J_ends, margin_px=st.margin_px, margin_rad=st.margin_rad,
                      min_singular=st.min_singular)
    for i, name in enumerate(("start", "goal")):
        if not bool(pv.valid[i]):
            raise ValueError(_invalid_message(name, pv, i, ends_q[i]))
    free = np.zeros(cap, bool)  # memory rows whose own reading is a free point (sampling targets)
    for c in range(0, count, FREE_CHUNK):
        n = min(FREE_CHUNK, count - c)
        rows = np.concatenate([np.arange(c, c + n), np.full(FREE_CHUNK - n, c)])
        fv = check_points(spec, mq[rows], my[rows], margin_px=st.margin_px, margin_rad=st.margin_rad,
                          min_singular=st.min_singular)
        free[c:c + n] = np.asarray(fv.valid)[:n]
    tq = np.zeros((2, T, spec.nq), np.float32)
    ty = np.zeros((2, T, spec.ny), np.float32)
    tJ = np.zeros((2, T, spec.ny, spec.nq), np.float32)
    tq[:, 0], ty[:, 0], tJ[:, 0] = ends_q, ends_y, J_ends
    row = np.full((2, T), -3, np.int32)
    row[:, 0] = START_ROW, GOAL_ROW
    node_of = np.full((2, cap + 2), -1, np.int32)
    node_of[0, START_ROW % (cap + 2)] = node_of[1, GOAL_ROW % (cap + 2)] = 0
    good = mv[:count] & np.all(np.isfinite(my[:count, : spec.ns]), axis=1)  # the sampling box: rows that see the target
    stats = np.zeros(len(Stat), np.int32)
    stats[Stat.MEASUREMENTS], stats[Stat.EXPLORATORY_MOTIONS] = measurements, exploratory_motions
    B, E, P = st.batch, st.explore_per_round, PATH_SLOTS
    i32 = lambda v: np.int32(v)  # noqa: E731
    return jax.device_put(PlannerState(
        mq=mq, my=my, mv=mv, free=free, label=np.zeros(cap, np.int8), count=i32(count), tq=tq, ty=ty, tJ=tJ,
        parent=np.full((2, T), -1, np.int32), row=row, alive=np.ones((2, T), bool), tn=np.ones(2, np.int32), node_of=node_of,
        seen_lo=mq[:count][good].min(0) if good.any() else np.zeros(spec.nq, np.float32),
        seen_hi=mq[:count][good].max(0) if good.any() else np.zeros(spec.nq, np.float32), seen=np.bool_(good.any()),
        pend_q=np.zeros((B, spec.nq), np.float32), pend_w=np.zeros(B, np.int32), pend_n=i32(0),
        req_q=np.zeros((E, spec.nq), np.float32), req_n=i32(0), key=key, explore_key=jax.random.key(0), rounds=i32(0), samples=i32(0),
        stats=stats, reasons=np.zeros(N_REASONS, np.int32), status=i32(Status.RUNNING), solution=np.zeros(4, np.int32),
        path_q=np.zeros((P, spec.nq), np.float32), path_y=np.zeros((P, spec.ny), np.float32),
        path_J=np.zeros((P, spec.ny, spec.nq), np.float32), path_swapped=np.zeros(P, bool), path_n=i32(0)))


ROUND_FIELDS = ("batch", "fit_slots", "connect_slots", "connect_fit_slots", "connect_steps", "k", "estimator", "n_subsets",
                "n_iter", "L", "grow_L", "explore_per_round", "explore_delta", "sample_margin", "memory_capacity",
                "tree_capacity")  # the settings a compiled plan depends on; every other number is traced or unused


def compiled_settings(st: PlannerSettings) -> PlannerSettings:
    """The settings as the compiled plan sees them (``ROUND_FIELDS``; the rest at their defaults): its static key."""
    return PlannerSettings(**{n: getattr(st, n) for n in ROUND_FIELDS})


def as_pytree(observer) -> jax.tree_util.Partial:
    """The observer as a pytree (``jax.tree_util.Partial``): its bound arrays (e.g. a world's noise and outlier
    ratio) are traced arguments of the compiled plan, its function the compilation's key."""
    return observer if isinstance(observer, jax.tree_util.Partial) else jax.tree_util.Partial(observer)


def plan_step(spec: Spec, st: PlannerSettings):
    """``step(state, pvec, observer) -> state``: one round, then its exploration through the observer."""
    round_, absorb = make_round(spec, st), make_absorb(spec, st)

    def step(s, pvec, observer):
        s = round_(s, pvec)
        measure = lambda x: absorb(x, observer(x.explore_key, explore_rows(spec, st, x)), pvec)  # noqa: E731
        return jax.lax.cond(s.req_n > 0, measure, lambda x: x, s)

    return step


@functools.partial(jax.jit, static_argnums=(0, 1), donate_argnums=2)
def jit_plan(spec: Spec, st: PlannerSettings, s: PlannerState, pvec, observer) -> PlannerState:
    """The whole plan in one ``lax.while_loop``."""
    TRACES["plan"] += 1
    step = plan_step(spec, st)
    return jax.lax.while_loop(lambda s: s.status == Status.RUNNING, lambda s: step(s, pvec, observer), s)


@functools.partial(jax.jit, static_argnums=(0, 1), donate_argnums=2)
def jit_round(spec: Spec, st: PlannerSettings, s: PlannerState, pvec) -> PlannerState:
    """One round (host mode)."""
    TRACES["round"] += 1
    return make_round(spec, st)(s, pvec)


@functools.partial(jax.jit, static_argnums=(0, 1), donate_argnums=2)
def jit_absorb(spec: Spec, st: PlannerSettings, s: PlannerState, y, pvec) -> PlannerState:
    """The round's exploration readings written in (host mode)."""
    return make_absorb(spec, st)(s, y, pvec)


def traceable(observer, spec: Spec, st: PlannerSettings) -> bool:
    """Whether ``observer`` is a JAX function of its configurations (it can run inside the compiled plan)."""
    R = st.explore_per_round * (2 * spec.nq + 1)
    try:
        out = jax.eval_shape(observer, jax.random.key(0), jax.ShapeDtypeStruct((R, spec.nq), jnp.float32))
    except Exception:  # noqa: BLE001 - any failure to trace means: call it from the host
        return False
    return getattr(out, "shape", None) == (R, spec.ny)


def run(observer, spec: Spec, state: PlannerState, st: PlannerSettings, mode: str) -> tuple[PlannerState, dict]:
    """Rounds until the plan ends; returns the final state and timings (s): compile, device, explore."""
    pvec = jnp.asarray(param_vector(st))
    c0 = compile_seconds()
    times = dict(compile_s=0.0, device_s=0.0, explore_s=0.0)
    if mode == "device":
        if st.max_time_s is not None:
            raise ValueError("settings.max_time_s needs host mode (a wall-clock budget is not reproducible on the device)")
        t = time.perf_counter()
        state = jit_plan(spec, compiled_settings(st), state, pvec, as_pytree(observer))
        jax.block_until_ready(state.status)
        times["compile_s"] = compile_seconds() - c0
        times["device_s"] = time.perf_counter() - t - times["compile_s"]
        return state, times
    if mode != "host":
        raise ValueError(f"mode must be 'device' or 'host', got {mode!r}")
    cst = compiled_settings(st)
    t0 = time.perf_counter()
    while True:
        t = time.perf_counter()
        state = jit_round(spec, cst, state, pvec)
        status, req_n = (int(v) for v in jax.device_get((state.status, state.req_n)))
        times["device_s"] += time.perf_counter() - t
        if req_n > 0:
            t = time.perf_counter()
            q = np.asarray(explore_rows(spec, st, state))
            y = observer(state.explore_key, q)
            state = jit_absorb(spec, cst, state, jnp.asarray(np.asarray(y, np.float32)), pvec)
            times["explore_s"] += time.perf_counter() - t
        if status != Status.RUNNING:
            break
        times["compile_s"] = compile_seconds() - c0
        if st.max_time_s is not None and time.perf_counter() - t0 - times["compile_s"] >= st.max_time_s:
            state = state.replace(status=jnp.int32(Status.TIME))
            break
    times["compile_s"] = compile_seconds() - c0
    times["device_s"] = max(times["device_s"] - times["compile_s"], 0.0)
    return state, times


__all__ = ["initial_state", "run", "traceable", "validate_inputs", "compiled_settings", "as_pytree", "plan_step", "jit_plan",
           "jit_round", "jit_absorb", "PATH_SLOTS", "ROUND_FIELDS"]
