"""Uncalibrated visual servoing (UVS) in closed loop: the jitted, batched rollout.

The controller follows image waypoints ``w_1 … w_{n-1}`` (target features, ns each) with
the uncalibrated law ``Δq = −λ Ĵ⁺ (ŝ − w_k)``. It sees only what the camera delivers
(``observer(key, q) -> y``) and its own joint readings; it never sees a model, a grading field or
the camera's noise level, which it measures (``vmrrt.model_free.track``). One control step at ``q_t``:

1. measure ``y_t``; predict each target point's track from its last update,
   ``x̂⁻_i = x_i + Ĵ_i (q_t − q_{a,i})`` with variance ``P⁻_i`` (``track.predict``); trust a delivered
   reading whose innovation ``‖s_i − x̂⁻_i‖`` is below
   ``max(gate_px, gate_sigmas σ̂) + gate_growth_px · age_i`` (``age_i``: steps since the
   point was last trusted), reject it for this step otherwise (outliers, swaps); Kalman-correct the
   trusted tracks (``track.correct``); ``σ̂`` is the noise measured so far (0 before
   ``noise_min_samples`` second differences: the gate is then today's ``gate_px``, the track the raw reading);
2. record the Ĵ-corrected second differences of points trusted three steps in a row into the
   noise window (``W = noise_window`` steps) and measure ``σ̂`` from it (``track.noise_scale``);
3. Broyden-update ``Ĵ`` with the filtered secant since the last update once the joints moved at
   least ``secant_step`` (``vmrrt.model_free.jacobian.broyden``, untrusted points keep their rows);
4. switch to the next waypoint when the largest trusted per-point track error is below
   ``max(waypoint_tol_px, waypoint_sigmas σ̂)``, or has not fallen by ``stall_px`` for ``stall_steps``
   steps (a waypoint whose readings do not fit one view; Ĵ restarts from the plan's estimate at the waypoint
   reached); stop at the last one after ``settle_needed`` fully trusted steps in a row with every
   track within ``max(goal_tol_px, goal_sigmas √P_i)`` of it (``P_i``: the track's variance): the servo
   stays at the goal until its tracks have averaged enough readings (``track_memory`` at most) for their
   noise to fall below ``goal_tol_px``, then accepts a track error within its own uncertainty;
5. with >= ``min_points`` trusted target points, step by the damped pseudo-inverse
   ``Δq = −λ (ĴᵀWĴ + μI + β I)⁻¹ (ĴᵀW e − β (q_k − q))`` (W: trusted rows, e: track errors), scaled to
   ``‖Δq‖∞ <= max_step`` and clipped into the data-sheet joint limits; with fewer, hold still,
   and after ``lost_steps`` such steps in a row stop as ``LOST``. ``q`` is never NaN.

The joint term ``β = joint_weight²`` (px²/rad²) exists for plans, whose waypoints carry the joint
readings ``q_k`` at which they were measured (data, not a model). The target's image pins down
``q`` well only in its strong directions: a 4-point planar target seen from ~0.3 m has one weak
(parallax) direction, along which the image changes by a few px per 0.1 rad, so a servo that
reaches each image waypoint within ``waypoint_tol_px`` may drift by 0.1–0.2 rad from the planned
corridor and let the obstacle hide a point. With ``β`` far below the squared strong singular
values of ``Ĵ`` the term decides only the weak direction: it is the least-squares step of the
image error plus a soft pull towards the planned joints. Without joint waypoints (the direct
baseline: NaN ``q_k``) ``β = 0``: the plain law. ``joint_weight`` is 400 px/rad (β = 1.6e5, below the
squared strong singular values, ~1e6): measured on the flagship with 30 plans × 4 rollouts per cell,
50 px/rad let one plan at 2 px noise and 20 % outliers end by OCCLUSION in 4 of its 4 rollouts, and
at 3 px and 30 % 5 of 120 rollouts; 200 px/rad none of either, and no change at 0.5 px. With 30 plans
× 8 rollouts at 3 px and 30 % outliers, 200 px/rad still let one plan's servo drift into the box
(5 of its 8 rollouts OCCLUSION, its joint path 19 px clear in ground truth); 400 px/rad none, and
0, 1, 2 px at 30 % and 0.5 px at 20 % stayed at 240/240, 2 px at 20 % at 120/120 (4 rollouts).

A rollout is written for one robot (``rollout``) and batched with ``jax.vmap``; plans of
different lengths are padded to a common ``Kmax`` (``pad_plan``). The jitted entry point is
``make_rollout(observer, spec, settings, horizon)``; it compiles once per batch size and plan length.

Shapes: ``T`` control steps, ``Kmax`` padded waypoints, ``nt`` target points, ``ns = 2 nt``, ``W`` noise window.

References:
  M. Jägersand, O. Fuentes, R. Nelson, ICRA 1997; K. Hosoda, M. Asada, IROS 1994 (Broyden UVS);
  F. Chaumette, S. Hutchinson, IEEE RAM 2006 (the servo law); R. E. Kalman, 1960 (the tracks).
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.compile_clock import TRACES
from vmrrt.model_free.jacobian import BroydenState, broyden
from vmrrt.model_free.explore import explore
from vmrrt.model_free.linalg import cholesky_solve
from vmrrt.model_free import track
from vmrrt.model_free.teach import median_observer, teach_median
from vmrrt.types import Observer, Spec, as_pytree



class Stop(enum.IntEnum):
    """Why the controller itself stopped (what it can know; ``vmrrt.world.grade.Outcome`` is the truth).

    RUNNING: not stopped within the horizon.
    GOAL:    every target point trusted and within ``goal_tol_px`` of the last waypoint.
    LOST:    fewer than ``min_points`` trusted target points for ``lost_steps`` steps in a row.
    """

    RUNNING = 0
    GOAL = 1
    LOST = 2


@dataclasses.dataclass(frozen=True)
class ServoSettings:
    """Controller gains and tolerances (hashable, static).

    Attributes:
      gain:            λ, fraction of the image error removed per step (error ∝ (1 − λ)^t)
      max_step:        largest joint motion per step, ∞-norm, rad
      damping:         μ of the damped pseudo-inverse, relative to trace(ĴᵀWĴ)/nq
      waypoint_tol_px: largest per-point track error at which an intermediate waypoint counts as reached
                       (the floor: ``waypoint_sigmas σ̂`` where larger)
      goal_tol_px:     largest per-point track error at which the last waypoint counts as reached (the floor:
                       ``goal_sigmas √P_i`` where larger, P_i the track's variance)
      settle_steps:    fully trusted steps within the goal tolerance in a row before GOAL (servoing on
                       meanwhile: one noisy reading below the tolerance is not a stop); the floor of ``settle_needed``
      gate_px:         innovation gate of a track updated at the previous step, px (the floor)
      gate_sigmas:     ... and at least this many times the measured noise σ̂
      gate_growth_px:  gate growth per step the point was not trusted, px
      waypoint_sigmas: intermediate waypoint tolerance in units of σ̂
      goal_sigmas:     goal tolerance in units of a track's standard deviation; GOAL needs
                       ``min(track_memory, (goal_sigmas σ̂ / goal_tol_px)²)`` settled steps at least
      track_memory:    a track averages at most about this many readings (variance floor σ̂² / track_memory)
      model_error:     κ: the tracks' process noise is κ times their predicted motion ‖Ĵ_i Δq‖ (1: Ĵ may be
                       wrong by its own size, so a moving track follows its readings and a resting one averages)
      prior_px:        standard deviation of the start features (the plan's first waypoint), px
      noise_window:    W, steps of second differences the noise is measured over (static)
      noise_min_samples: second differences (coordinates) needed before σ̂ is used
      stall_steps:     an intermediate waypoint also counts as reached after this many steps in which its track
                       error did not fall by ``stall_px`` (its readings may not fit one view: the servo is as
                       close as it gets, and the next waypoint leads on)
      stall_px:        the fall that counts as progress, px
      min_points:      trusted target points needed to move (3: the image error has full rank)
      lost_steps:      steps in a row with fewer than ``min_points`` before the rollout is LOST
      secant_step:     joint motion ‖Δq‖ (rad) between two Broyden updates (longer secants, less noise)
      alpha:           Broyden step α
      max_innovation:  Broyden's per-point innovation guard, px
      joint_margin:    distance kept from the joint limits, rad
      joint_weight:    √β, px/rad: weight of the pull towards the plan's joint waypoints (0: image only)
    """

    gain: float = 0.3
    max_step: float = 0.03
    damping: float = 1e-6
    waypoint_tol_px: float = 6.0
    goal_tol_px: float = 1.5
    settle_steps: int = 3
    gate_px: float = 8.0
    gate_sigmas: float = 6.0
    gate_growth_px: float = 2.0
    waypoint_sigmas: float = 2.0
    goal_sigmas: float = 2.5
    model_error: float = 1.0
    track_memory: float = 8.0
    prior_px: float = 2.0
    noise_window: int = 32
    noise_min_samples: int = 16
    stall_steps: int = 40
    stall_px: float = 0.5
    min_points: int = 3
    lost_steps: int = 10
    secant_step: float = 0.02
    alpha: float = 0.2
    max_innovation: float = 25.0
    joint_margin: float = 1e-3
    joint_weight: float = 400.0

    def __post_init__(self):
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(f"servo gain must lie in (0, 1], got {self.gain}")
        for name in ("max_step", "waypoint_tol_px", "goal_tol_px", "gate_px", "secant_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"servo setting {name} must be > 0, got {getattr(self, name)}")
        if not self.track_memory >= 1:
            raise ValueError(f"servo setting track_memory must be >= 1, got {self.track_memory}")
        for name in ("joint_weight", "gate_sigmas", "waypoint_sigmas", "goal_sigmas", "model_error", "prior_px"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"servo setting {name} must be >= 0, got {getattr(self, name)}")
        if self.noise_window < 1 or self.noise_min_samples < 1:
            raise ValueError(f"noise_window and noise_min_samples must be >= 1, got {self.noise_window}, {self.noise_min_samples}")
        if self.stall_steps < 1 or not self.stall_px >= 0:
            raise ValueError(f"stall_steps must be >= 1 and stall_px >= 0, got {self.stall_steps}, {self.stall_px}")
        if self.lost_steps < 1 or self.min_points < 1 or self.settle_steps < 1:
            raise ValueError(f"lost_steps and min_points must be >= 1, got {self.lost_steps}, {self.min_points}")

    def replace(self, **kw) -> "ServoSettings":
        return dataclasses.replace(self, **kw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ServoState:
    """Controller state of one rollout (the true state is ``q`` itself).

    Attributes:
      q:        joint angles                                      (nq,)
      jac:      Broyden state of the target rows of Ĵ              (ns, nq)
      wp:       index of the waypoint servoed to                   ()
      anchor:   each target point's track at its last update, px   (nt, 2)
      anchor_q: joint angles of that update                        (nt, nq)
      var:      the track's variance per coordinate there, px²     (nt,)
      age:      steps since each point was last trusted            (nt,)
      last:     the last two readings of each point (t−1, t−2)     (2, nt, 2)
      last_q:   joint angles at t−1, t−2                           (2, nq)
      streak:   steps in a row each point was trusted              (nt,)
      window:   |second differences| of the last W steps, NaN: none (W, nt, 2)
      noise:    σ̂, the measured pixel noise, px                    ()
      t:        control steps taken (the window's ring index)      ()
      q_ref:    joint angles of the last Broyden secant end        (nq,)
      s_ref:    trusted readings there, NaN where not              (ns,)
      short:    steps in a row with too few trusted points         ()
      settled:  fully trusted steps in a row within the goal tolerance ()
      best:     smallest track error to the current intermediate waypoint so far, px ()
      stall:    steps since ``best`` last fell by ``stall_px``          ()
      stop:     ``Stop`` code; the rollout is frozen once nonzero  ()
      steps:    motions made                                       ()
    """

    q: jax.Array
    jac: BroydenState
    wp: jax.Array
    anchor: jax.Array
    anchor_q: jax.Array
    var: jax.Array
    age: jax.Array
    last: jax.Array
    last_q: jax.Array
    streak: jax.Array
    window: jax.Array
    noise: jax.Array
    t: jax.Array
    q_ref: jax.Array
    s_ref: jax.Array
    short: jax.Array
    settled: jax.Array
    best: jax.Array
    stall: jax.Array
    stop: jax.Array
    steps: jax.Array

    def replace(self, **kw) -> "ServoState":
        return dataclasses.replace(self, **kw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trace:
    """Per-step record of one rollout (batched: leading axis B). Step t measures at ``q[t]``.

    Attributes:
      q:       true joint angles, q[0] the start, q[t+1] after step t   (T+1, nq)
      s:       measured target features as delivered                   (T, ns)
      trusted: target points the controller trusted                    (T, nt)
      wp:      waypoint servoed to                                     (T,)
      error:   largest trusted per-point track error to that waypoint, px (T,)
      noise:   σ̂ after step t, px (0: not measured yet)                (T,)
      done:    stopped before step t (frozen, no motion)               (T,)
    """

    q: jax.Array
    s: jax.Array
    trusted: jax.Array
    wp: jax.Array
    error: jax.Array
    noise: jax.Array
    done: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rollout:
    """Result of a rollout (batched: leading axis B).

    Attributes:
      q:          final joint angles                               (nq,)
      stop:       ``Stop`` code                                     ()
      steps:      motions made                                      ()
      wp:         final waypoint index                              ()
      first_short: first step with fewer than ``min_points`` trusted target points (the target lost), −1 ()
      noise:      σ̂ at the end, px (0: not measured)                 ()
      trace:      per-step record, or None when not recorded
    """

    q: jax.Array
    stop: jax.Array
    steps: jax.Array
    wp: jax.Array
    first_short: jax.Array
    noise: jax.Array
    trace: Trace | None


# --------------------------------------------------------------------------------- kernels


def control(J: jax.Array, e: jax.Array, w: jax.Array, gain: float, damping: float,
            dq_plan: jax.Array | None = None, beta: float = 0.0) -> jax.Array:
    """Damped pseudo-inverse step ``−λ (JᵀWJ + μI + βI)⁻¹ (JᵀW e − β dq_plan)`` over the trusted rows.

    Args:
      J:       Jacobian estimate of the target rows, px/rad       (ns, nq)
      e:       image error s − w (any value where not trusted)    (ns,)
      w:       row is trusted                                      (ns,)
      gain:    λ
      damping: μ relative to trace(JᵀWJ)/nq
      dq_plan: q_k − q, towards the plan's joint waypoint; NaN or None: no joint term   (nq,)
      beta:    weight of the joint term, px²/rad²

    Returns:
      joint step, rad                                              (nq,)
    """
    nq = J.shape[1]
    wf = w.astype(J.dtype)
    Jw = J * wf[:, None]
    e = jnp.where(w, e, 0.0)
    G = jnp.sum(Jw[:, :, None] * Jw[:, None, :], axis=0)  # JᵀWJ, as broadcast arithmetic (a dot per rollout does not fuse)
    mu = damping * jnp.trace(G) / nq + 1e-12
    b = jnp.sum(Jw * e[:, None], axis=0)
    if dq_plan is not None and beta > 0:
        has = jnp.all(jnp.isfinite(dq_plan))
        bt = jnp.where(has, beta, 0.0).astype(J.dtype)
        b = b - bt * jnp.where(has, dq_plan, 0.0)
        mu = mu + bt
    A = G + mu * jnp.eye(nq, dtype=J.dtype)
    return -gain * cholesky_solve(A, [b[i][None] for i in range(nq)], floor=mu)[:, 0]


def settle_needed(settings: ServoSettings, noise):
    """Settled steps needed before GOAL at measured noise ``σ̂`` (px): ``max(settle_steps, min(track_memory, (goal_sigmas σ̂ / goal_tol_px)²))``,
    the readings a track must average for its noise to fall below ``goal_tol_px`` (today's ``settle_steps`` when noise-free)."""
    st = settings
    return jnp.maximum(st.settle_steps, jnp.minimum(st.track_memory, (st.goal_sigmas * noise / st.goal_tol_px) ** 2))


def step(settings: ServoSettings, spec: Spec, plan_s, plan_J, n_wp, state: ServoState, y: jax.Array, plan_q=None):
    """One control step of one rollout, given the reading ``y`` (ny,) at ``state.q``; ``plan_q`` (Kmax, nq)
    the joint waypoints (None or NaN rows: image only).

    Returns the next state and the step's record (s, trusted, wp, error, noise, done).
    """
    st = settings
    nt, nq = spec.ntarget, spec.nq
    lo = jnp.asarray(spec.q_low, state.q.dtype) + st.joint_margin
    hi = jnp.asarray(spec.q_high, state.q.dtype) - st.joint_margin
    upd = broyden(st.alpha, 0.0, st.max_innovation).update
    q, J = state.q, state.jac.J
    done = state.stop != Stop.RUNNING
    s = y[: 2 * nt].astype(q.dtype)
    sp = s.reshape(nt, 2)
    sigma = state.noise

    # 1. innovation gate against each track's prediction, then the Kalman correction
    Jp = J.reshape(nt, 2, nq)
    pred, var_pred = track.predict(state.anchor, state.var, state.anchor_q, Jp, q, st.model_error)
    finite = jnp.all(jnp.isfinite(sp), axis=-1)
    innov = jnp.linalg.norm(jnp.where(finite[:, None], sp - pred, 0.0), axis=-1)
    gate = jnp.maximum(st.gate_px, st.gate_sigmas * sigma) + st.gate_growth_px * state.age
    trusted = finite & (innov <= gate)
    xf, var = track.correct(pred, var_pred, sp, trusted, sigma**2, st.track_memory)
    rows = jnp.repeat(trusted, 2)
    sf = xf.reshape(-1)
    s_t = jnp.where(rows, sf, jnp.nan)  # the filtered tracks enter the Broyden secant

    # 2. the noise: second differences of points trusted three steps in a row
    d2 = track.second_difference(sp, state.last[0], state.last[1], Jp, q, state.last_q[0], state.last_q[1])
    three = trusted & (state.streak >= 2)
    window = state.window.at[state.t % st.noise_window].set(jnp.where(three[:, None], jnp.abs(d2), jnp.nan))
    noise = track.noise_scale(window, st.noise_min_samples)
    last = jnp.stack([jnp.where(trusted[:, None], sp, state.last[0]), state.last[0]])
    last_q = jnp.stack([q, state.last_q[0]])
    streak = jnp.where(trusted, state.streak + 1, 0)

    # 3. Broyden update over the filtered secant since the last update
    dq_ref = q - state.q_ref
    moved = jnp.sqrt(jnp.sum(dq_ref**2)) >= st.secant_step
    jac = jax.tree.map(lambda a, b: jnp.where(moved, a, b), upd(state.jac, dq_ref, s_t - state.s_ref), state.jac)
    q_ref = jnp.where(moved, q, state.q_ref)
    s_ref = jnp.where(moved, s_t, state.s_ref)
    anchor = jnp.where(trusted[:, None], xf, state.anchor)
    var = jnp.where(trusted, var, state.var)  # an untrusted track keeps its last update (predict grows it from there)
    anchor_q = jnp.where(trusted[:, None], q[None, :], state.anchor_q)
    age = jnp.where(trusted, 0, state.age + 1)
    n_ok = jnp.sum(trusted)
    enough = n_ok >= st.min_points

    def dist(k):
        return jnp.linalg.norm((xf - plan_s[k].reshape(nt, 2)), axis=-1)

    def err(k):
        return jnp.max(jnp.where(trusted, dist(k), 0.0))

    # 4. waypoint switching; the estimate restarts from the plan's at the waypoint reached
    wp = state.wp
    final = wp >= n_wp - 1
    e_wp = err(wp)
    better = e_wp < state.best - st.stall_px
    best = jnp.where(enough & better, e_wp, state.best)
    stall = jnp.where(enough & ~better, state.stall + 1, jnp.where(enough, 0, state.stall))
    reached = e_wp <= jnp.maximum(st.waypoint_tol_px, st.waypoint_sigmas * noise)
    switch = ~final & enough & (reached | (stall >= st.stall_steps))
    best = jnp.where(switch, jnp.inf, best)
    stall = jnp.where(switch, 0, stall)
    J_now = jnp.where(switch, plan_J[wp].astype(q.dtype), jac.J)
    jac = jac.replace(J=J_now)
    wp = jnp.where(switch, wp + 1, wp)
    e_max = err(wp)
    goal_tol = jnp.maximum(st.goal_tol_px, st.goal_sigmas * jnp.sqrt(var))  # per point: the track's own uncertainty
    at_goal = (wp >= n_wp - 1) & jnp.all(jnp.where(trusted, dist(wp) <= goal_tol, True))
    settled = jnp.where(at_goal, state.settled + jnp.all(trusted).astype(jnp.int32), 0)
    goal = settled >= settle_needed(st, noise)
    short = jnp.where(enough, 0, state.short + 1)
    lost = short >= st.lost_steps

    # 5. the motion
    e = jnp.where(rows, sf - plan_s[wp].astype(q.dtype), 0.0)
    dq_plan = None if plan_q is None else plan_q[wp].astype(q.dtype) - q
    dq = control(J_now, e, rows, st.gain, st.damping, dq_plan, st.joint_weight**2)
    dq = jnp.where(jnp.all(jnp.isfinite(dq)), dq, 0.0)
    dq = dq * jnp.minimum(1.0, st.max_step / jnp.maximum(jnp.max(jnp.abs(dq)), 1e-30))
    halt = done | goal | lost | ~enough
    q_new = jnp.where(halt, q, jnp.clip(q + dq, lo, hi))
    stop = jnp.where(done, state.stop, jnp.where(goal, Stop.GOAL, jnp.where(lost, Stop.LOST, Stop.RUNNING)))
    new = ServoState(q=q_new, jac=jac, wp=wp, anchor=anchor, anchor_q=anchor_q, var=var, age=age, last=last,
                     last_q=last_q, streak=streak, window=window, noise=noise, t=state.t + 1, q_ref=q_ref, s_ref=s_ref,
                     short=short, settled=settled, best=best, stall=stall, stop=stop.astype(jnp.int32), steps=state.steps + (~halt).astype(jnp.int32))
    # a frozen rollout keeps its whole state
    new = jax.tree.map(lambda a, b: jnp.where(done, b, a), new, state)
    return new, (s, trusted, wp, e_max, new.noise, done)


def init_state(settings: ServoSettings, q0, s0, J0) -> ServoState:
    """Controller state at the start ``q0`` (nq,), with start features ``s0`` (ns,) and ``Ĵ0`` (ns, nq)."""
    nt, nq = s0.shape[0] // 2, q0.shape[0]
    dt = q0.dtype
    jac = broyden(settings.alpha, 0.0, settings.max_innovation).init(J0.astype(dt))
    s0p = s0.reshape(nt, 2).astype(dt)
    zero = lambda shape=(): jnp.zeros(shape, jnp.int32)  # noqa: E731
    return ServoState(q=q0, jac=jac, wp=zero(), anchor=s0p, anchor_q=jnp.broadcast_to(q0, (nt, nq)),
                      var=jnp.full(nt, settings.prior_px**2, dt), age=zero(nt), last=jnp.stack([s0p, s0p]),
                      last_q=jnp.stack([q0, q0]), streak=zero(nt),
                      window=jnp.full((settings.noise_window, nt, 2), jnp.nan, dt), noise=jnp.zeros((), dt), t=zero(),
                      q_ref=q0, s_ref=s0.astype(dt), short=zero(), settled=zero(),
                      best=jnp.full((), jnp.inf, dt), stall=zero(), stop=zero(), steps=zero())


def rollout(observer: Observer, spec: Spec, settings: ServoSettings, horizon: int, record: bool,
            key, q0, plan_s, plan_J, n_wp, plan_q=None) -> Rollout:
    """``horizon`` control steps of one robot in closed loop with ``observer`` (``lax.scan``).

    Args:
      observer: the camera, ``(key, q (B, nq)) -> y (B, ny)``; called with B = 1 per step
      spec:     the scene's data sheet (joint limits, point counts), static
      settings: ``ServoSettings``, static
      horizon:  T, static
      record:   keep the per-step ``Trace``, static
      key:      PRNG key of this rollout's measurements
      q0:       start joint angles, rad                                   (nq,)
      plan_s:   image waypoints, ``plan_s[0]`` the start features, padded   (Kmax, ns)
      plan_J:   Jacobian estimate of the target rows at each waypoint       (Kmax, ns, nq)
      n_wp:     number of real waypoints (>= 1)                             ()
      plan_q:   joint angles of each waypoint, padded; None: image only     (Kmax, nq)

    Returns:
      ``Rollout``; batch with ``jax.vmap`` (keys, starts and plans).

    References:
      Jägersand et al., ICRA 1997; Chaumette & Hutchinson, IEEE RAM 2006.
    """
    q0 = jnp.asarray(q0, jnp.float32)
    state = init_state(settings, q0, plan_s[0], plan_J[0])
    state = state.replace(wp=jnp.minimum(1, n_wp - 1).astype(jnp.int32))
    first = jnp.full((), -1, jnp.int32)

    def read(t, q):  # the reading of step t at q
        return observer(jax.random.fold_in(key, t), q[None])[0]

    # The reading of the next step is taken at the end of a step and carried: a loop-carried buffer, so the
    # camera runs once per step. Read and used within one step, XLA fused the camera (noise included,
    # hundreds of elementwise ops) into each of the step's consumers of the reading and ran it 5-6 times.
    def body(carry, t):
        state, first, y = carry
        q = state.q
        new, (s, trusted, wp, e_max, noise, done) = step(settings, spec, plan_s, plan_J, n_wp, state, y, plan_q)
        first = jnp.where((first < 0) & ~done & (jnp.sum(trusted) < settings.min_points), t, first)
        out = (q, s, trusted, wp, e_max, noise, done) if record else None
        return (new, first, read(t + 1, new.q)), out

    (state, first, _), out = jax.lax.scan(body, (state, first, read(0, state.q)), jnp.arange(horizon))
    trace = None
    if record:
        q, s, trusted, wp, e_max, noise, done = out
        trace = Trace(q=jnp.concatenate([q, state.q[None]]), s=s, trusted=trusted, wp=wp, error=e_max, noise=noise,
                      done=done)
    return Rollout(q=state.q, stop=state.stop, steps=state.steps, wp=state.wp, first_short=first, noise=state.noise,
                   trace=trace)


def make_rollout(observer: Observer, spec: Spec, settings: ServoSettings, horizon: int, record: bool = True,
                 shared_plan: bool = False):
    """The jitted, batched entry point ``(keys (B,), q0 (B, nq), plan_s, plan_J, n_wp, plan_q=None) -> Rollout``.

    With ``shared_plan`` the plan arrays are unbatched (one plan for every rollout: (Kmax, ns),
    (Kmax, ns, nq), (), (Kmax, nq)); otherwise they carry the batch axis B. ``plan_q`` None: the
    image-only law. Compiles once per shape; the observer is an argument of the program (``as_pytree``),
    so observers of one function (every world of a scene and of its variants) share the compilation.
    """
    if horizon < 1:
        raise ValueError(f"servo horizon must be >= 1 step, got {horizon}")
    program, obs = _rollout_program(spec, settings, int(horizon), bool(record), bool(shared_plan)), as_pytree(observer)

    def run(keys, q0, plan_s, plan_J, n_wp, plan_q=None):
        return program(obs, keys, q0, plan_s, plan_J, n_wp, plan_q)

    return run


@functools.lru_cache(maxsize=32)
def _rollout_program(spec: Spec, settings: ServoSettings, horizon: int, record: bool, shared_plan: bool):
    def run(observer, keys, q0, plan_s, plan_J, n_wp, plan_q=None):
        TRACES["rollout"] += 1
        one = lambda k, q, s, J, n, pq: rollout(observer, spec, settings, horizon, record, k, q, s, J, n, pq)  # noqa: E731
        axes = (0, 0, None, None, None, None) if shared_plan else 0
        return jax.vmap(one, in_axes=axes)(keys, q0, plan_s, plan_J, n_wp, plan_q)

    return jax.jit(run)


# ------------------------------------------------------------------------------ plan inputs


def pad_plan(s: np.ndarray, J: np.ndarray, kmax: int | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Pads one plan's waypoints by repeating the last one.

    Args:
      s:    image waypoints, target features (or full readings: the first ns columns are used) (K, ns)
      J:    Jacobian estimates (target rows, or all ny rows)                                   (K, ns, nq)
      kmax: padded length (default K)

    Returns:
      (s (kmax, ns), J (kmax, ns, nq), K), float32
    """
    s, J = np.asarray(s, np.float32), np.asarray(J, np.float32)
    if s.ndim != 2 or J.ndim != 3 or len(s) != len(J) or len(s) < 1:
        raise ValueError(f"a plan needs waypoints s (K, ns) and Jacobians J (K, ns, nq) with K >= 1, got {s.shape}, {J.shape}")
    ns = s.shape[1]
    if J.shape[1] < ns:
        raise ValueError(f"plan Jacobians have {J.shape[1]} rows, fewer than the {ns} waypoint coordinates")
    J = J[:, :ns]
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(J))):
        raise ValueError("plan waypoints and Jacobians must be finite (NaN in the goal or a waypoint)")
    K = len(s)
    kmax = K if kmax is None else kmax
    if kmax < K:
        raise ValueError(f"cannot pad a plan of {K} waypoints to {kmax}")
    idx = np.minimum(np.arange(kmax), K - 1)
    return s[idx], J[idx], K


def direct_start(key, observer: Observer, spec: Spec, q0, q_goal, *, delta: float = 0.02, repeats: int = 9):
    """The direct baseline's inputs, from the camera only: a 2-waypoint plan (start, goal).

    ``Ĵ0`` comes from orthogonal exploratory motions ``q0 ± δ eᵢ`` (``vmrrt.model_free.explore``), each measured
    ``repeats`` times and taken by its per-coordinate median (robust to outlier readings); the start
    features are the median at ``q0``; the goal features ``s*`` are taught by showing (``teach_median``).

    Args:
      key:    PRNG key
      q0:     start joint angles                                 (nq,)
      q_goal: joint angles the goal image is taught at           (nq,)

    Returns:
      (plan_s (2, ns), plan_J (2, ns, nq)); batch with ``jax.vmap``.

    References:
      Jägersand et al., ICRA 1997 (exploratory motions).
    """
    ns = spec.ns
    k_exp, k_teach = jax.random.split(key)
    q0 = jnp.asarray(q0, jnp.float32)
    ex = explore(k_exp, median_observer(observer, repeats), q0[None], delta, spec.limits)
    J0 = ex.J[0, :ns]
    s_star = teach_median(k_teach, observer, q_goal, ns, repeats)
    return jnp.stack([ex.y[0, :ns], s_star]), jnp.stack([J0, J0])


__all__ = ["Rollout", "ServoSettings", "ServoState", "Stop", "Trace", "control", "direct_start", "init_state",
           "make_rollout", "pad_plan", "rollout", "settle_needed", "step"]
