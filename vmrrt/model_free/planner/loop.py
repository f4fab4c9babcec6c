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

from vmrrt.exported import exported_jit
from vmrrt.model_free.compile_clock import TRACES, compile_seconds
from vmrrt.model_free.estimate import estimate_jacobians
from vmrrt.model_free.memory import Memory
from vmrrt.model_free.planner.proposals import param_vector
from vmrrt.model_free.planner.rounds import explore_rows, make_absorb, make_round
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.state import GOAL_ROW, N_REASONS, START_ROW, PlannerState, Stat, Status
from vmrrt.model_free.teach import consensus
from vmrrt.model_free.validity import check_points
from vmrrt.types import Reason, Spec, as_pytree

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
    """The state before the first round (on the device); ValueError for a bad problem."""
    problem = dict(start_y=start_y, goal_s=goal_s, memory=memory, start_q=start_q, goal_q=goal_q, key=key,
                   measurements=measurements, exploratory_motions=exploratory_motions)
    return jax.device_put(jax.tree.map(lambda a: a[0], initial_states(spec, [problem], settings, indexed=False)))


def initial_states(spec: Spec, problems, settings: PlannerSettings, chunk: int = 1, indexed: bool = True) -> PlannerState:
    """The states before the first round of many problems, stacked (host numpy, a leading problem axis).

    ``problems``: dicts of ``initial_state``'s arguments (``start_y``, ``goal_s``, ``memory``, ``start_q``,
    ``goal_q``, ``key``, optionally ``measurements``, ``exploratory_motions``). The roots' robust Jacobians
    and the start, goal and prefill checks run in batched calls of ``chunk`` problems (a problem's state
    depends on this count, not on the other problems of its call). ValueError for a bad problem (naming its
    index when ``indexed``)."""
    st = settings
    cap, T, P = st.memory_capacity, st.tree_capacity, PATH_SLOTS
    n = len(problems)
    # host: the problems' arrays, checked
    mq = np.zeros((n, cap, spec.nq), np.float32)
    my = np.full((n, cap, spec.ny), np.nan, np.float32)
    mv = np.zeros((n, cap), bool)
    ends_q = np.zeros((n, 2, spec.nq), np.float32)
    ends_y0 = np.full((n, 2, spec.ny), np.nan, np.float32)
    count = np.zeros(n, np.int32)
    keys, k_init = [], []
    for i, pr in enumerate(problems):
        try:
            start_y, goal_s, start_q, goal_q = validate_inputs(spec, pr["start_y"], pr["goal_s"], pr["memory"],
                                                               pr["start_q"], pr["goal_q"], st)
        except ValueError as e:
            raise ValueError(f"problem {i}: {e}" if indexed else str(e)) from None
        m = pr["memory"]
        c = count[i] = int(m.count)
        mq[i, :c], my[i, :c], mv[i, :c] = (np.asarray(a)[:c] for a in (m.q, m.y, m.valid))
        ends_q[i] = start_q, goal_q
        ends_y0[i, 0], ends_y0[i, 1, : spec.ns] = start_y, goal_s
        key, ki = jax.random.split(pr["key"])
        keys.append(np.asarray(jax.random.key_data(key))), k_init.append(np.asarray(jax.random.key_data(ki)))
    # device, batched: the roots (start: taught reading; goal: taught target, obstacle predicted by the robust
    # fit); the roots' neighbourhoods hold every teaching reading at the keyframe itself (5 or more at one
    # configuration): twice k neighbours keep the exploration around it in the fit
    pad = -n % chunk
    padded = lambda a: np.concatenate([a, np.repeat(a[-1:], pad, 0)]) if pad else a  # noqa: E731
    kd = np.stack(k_init + [k_init[-1]] * pad)
    fit = (2 * st.k, st.estimator, st.n_subsets, st.n_iter, float(st.fit_radius))
    args = [padded(a) for a in (mq, my, mv, count, ends_q, ends_y0)] + [kd]  # padded once, sliced per call
    fits = jax.device_get([_root_fits(spec, fit, *(a[c:c + chunk] for a in args)) for c in range(0, n + pad, chunk)])
    J_ends, y_pred = (np.concatenate([f[i] for f in fits])[:n] for i in (0, 1))
    # obstacle readings at the goal: the consensus of the readings taken there (teaching), else the fit
    ends_y = ends_y0.copy()
    ends_y[:, 1, spec.ns:] = y_pred[:, 1, spec.ns:]
    for i in range(n):
        c = count[i]
        at_goal = mv[i, :c] & (np.linalg.norm(mq[i, :c] - ends_q[i, 1], axis=1) < 1e-6)
        if at_goal.sum() >= 3 and spec.nobstacle > 0:
            ends_y[i, 1, spec.ns:] = consensus(my[i, :c][at_goal, spec.ns:], int(at_goal.sum()), st.teach_agree_px)[0]
    margins = dict(margin_px=st.margin_px, margin_rad=st.margin_rad, min_singular=st.min_singular)
    pv = _checked(spec, padded(ends_q).reshape(-1, spec.nq), padded(ends_y).reshape(-1, spec.ny), 2 * chunk,
                  J=padded(J_ends).reshape(-1, spec.ny, spec.nq), **margins)
    for i in range(n):
        for e, name in enumerate(("start", "goal")):
            if not bool(pv.valid[2 * i + e]):
                msg = _invalid_message(name, pv, 2 * i + e, ends_q[i, e])
                raise ValueError(f"problem {i}: {msg}" if indexed else msg)
    # memory rows whose own reading is a free point (sampling targets): every problem's filled rows, in calls of
    # FREE_CHUNK rows per problem of the chunk
    filled = np.concatenate([np.stack([np.full(c, i), np.arange(c)], 1) for i, c in enumerate(count)])
    fv = _checked(spec, mq[filled[:, 0], filled[:, 1]], my[filled[:, 0], filled[:, 1]], FREE_CHUNK * chunk, **margins)
    free = np.zeros((n, cap), bool)
    free[filled[:, 0], filled[:, 1]] = fv.valid
    tq = np.zeros((n, 2, T, spec.nq), np.float32)
    ty = np.zeros((n, 2, T, spec.ny), np.float32)
    tJ = np.zeros((n, 2, T, spec.ny, spec.nq), np.float32)
    tq[:, :, 0], ty[:, :, 0], tJ[:, :, 0] = ends_q, ends_y, J_ends
    row = np.full((n, 2, T), -3, np.int32)
    row[:, :, 0] = START_ROW, GOAL_ROW
    node_of = np.full((n, 2, cap + 2), -1, np.int32)
    node_of[:, 0, START_ROW % (cap + 2)] = node_of[:, 1, GOAL_ROW % (cap + 2)] = 0
    # the sampling box: rows that see the target
    good = mv & np.all(np.isfinite(my[:, :, : spec.ns]), axis=2)
    seen = good.any(axis=1)
    seen_lo = np.where(good[..., None], mq, np.inf).min(axis=1)
    seen_hi = np.where(good[..., None], mq, -np.inf).max(axis=1)
    seen_lo[~seen], seen_hi[~seen] = 0.0, 0.0
    stats = np.zeros((n, len(Stat)), np.int32)
    stats[:, Stat.MEASUREMENTS] = [pr.get("measurements", 0) for pr in problems]
    stats[:, Stat.EXPLORATORY_MOTIONS] = [pr.get("exploratory_motions", 0) for pr in problems]
    B, E = st.batch, st.explore_per_round
    full = lambda shape, v, dt: np.full((n,) + shape, v, dt)  # noqa: E731
    return PlannerState(
        mq=mq, my=my, mv=mv, free=free, label=full((cap,), 0, np.int8), count=count, tq=tq, ty=ty, tJ=tJ,
        parent=full((2, T), -1, np.int32), row=row, alive=full((2, T), True, bool), tn=full((2,), 1, np.int32),
        node_of=node_of, seen_lo=seen_lo.astype(np.float32), seen_hi=seen_hi.astype(np.float32), seen=seen,
        pend_q=full((B, spec.nq), 0, np.float32), pend_w=full((B,), 0, np.int32), pend_n=full((), 0, np.int32),
        req_q=full((E, spec.nq), 0, np.float32), req_n=full((), 0, np.int32),
        key=jax.random.wrap_key_data(np.stack(keys)), explore_key=jax.random.wrap_key_data(np.zeros_like(np.stack(keys))),
        rounds=full((), 0, np.int32), samples=full((), 0, np.int32), stats=stats,
        reasons=full((N_REASONS,), 0, np.int32), status=full((), int(Status.RUNNING), np.int32),
        solution=full((4,), 0, np.int32), path_q=full((P, spec.nq), 0, np.float32),
        path_y=full((P, spec.ny), 0, np.float32), path_J=full((P, spec.ny, spec.nq), 0, np.float32),
        path_swapped=full((P,), False, bool), path_n=full((), 0, np.int32))


@exported_jit(static_argnums=(0, 1))
def _root_fits(spec: Spec, fit: tuple, mq, my, mv, count, ends_q, ends_y, key_data):
    """The robust fits (``fit``: k, estimator, n_subsets, n_iter, radius) at both roots of each problem:
    J (c, 2, ny, nq), y_pred (c, 2, ny)."""
    k, estimator, n_subsets, n_iter, radius = fit

    def one(mq, my, mv, count, q, y, kd):
        memory = Memory(q=mq, y=my, valid=mv, count=count, capacity=mq.shape[0], nq=spec.nq, ny=spec.ny)
        est = estimate_jacobians(memory, q, y, k=k, estimator=estimator, radius=radius,
                                 key=jax.random.wrap_key_data(kd), n_subsets=n_subsets, n_iter=n_iter)
        return est.J, est.y_pred

    return jax.vmap(one)(mq, my, mv, count, ends_q, ends_y, key_data)


def _checked(spec: Spec, q, y, rows: int, J=None, **margins):
    """``check_points`` over the rows of q (R, nq), y (R, ny) in calls of ``rows`` rows (the last padded); fetched
    (every call dispatched first, then all fetched at once: no wait for the device between calls)."""
    R = q.shape[0]
    out = []
    for c in range(0, R, rows):
        idx = np.minimum(np.arange(c, c + rows), R - 1)
        out.append(check_points(spec, q[idx], y[idx], J=None if J is None else J[idx], **margins))
    return jax.tree.map(lambda *a: np.concatenate(a)[:R], *jax.device_get(out))


ROUND_FIELDS = ("batch", "fit_slots", "connect_slots", "connect_fit_slots", "connect_steps", "k", "estimator", "n_subsets",
                "n_iter", "L", "grow_L", "explore_per_round", "explore_delta", "sample_margin", "memory_capacity",
                "tree_capacity")  # the settings a compiled plan depends on; every other number is traced or unused


def compiled_settings(st: PlannerSettings) -> PlannerSettings:
    """The settings as the compiled plan sees them (``ROUND_FIELDS``; the rest at their defaults): its static key."""
    return PlannerSettings(**{n: getattr(st, n) for n in ROUND_FIELDS})


def plan_step(spec: Spec, st: PlannerSettings):
    """``step(state, pvec, observer) -> state``: one round, then its exploration through the observer."""
    round_, absorb = make_round(spec, st), make_absorb(spec, st)

    R = st.explore_per_round * (2 * spec.nq + 1)

    def step(s, pvec, observer):
        s = round_(s, pvec)
        # the observer runs only when the round asks (as in host mode); the cond's output is the readings
        # alone, and absorbing none (req_n == 0) changes nothing, so the state never passes through a cond
        y = jax.lax.cond(s.req_n > 0, lambda q: observer(s.explore_key, q).astype(jnp.float32),
                         lambda q: jnp.full((R, spec.ny), jnp.nan, jnp.float32), explore_rows(spec, st, s))
        return absorb(s, y, pvec)

    return step


@exported_jit(static_argnums=(0, 1), donate_argnums=(2,))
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
        # committed to its device, as a batch's last plan is (batch._planned): jit keys its programs on that
        state = jax.device_put(state, jax.devices()[0])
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


__all__ = ["initial_state", "initial_states", "run", "traceable", "validate_inputs", "compiled_settings", "plan_step", "jit_plan",
           "jit_round", "jit_absorb", "PATH_SLOTS", "ROUND_FIELDS"]
