"""OMPL as a peer planner: RRTConnect in joint space, on the same problems and seeds as vmrrt.

* ``ompl-rrtconnect``: its state validity checker and motion validator ask vmrrt's own model-free
  validity, one state (one edge) at a time: the reading at a state is the robust Jacobian fit of the
  same pre-filled memory that ``vmrrt.plan`` starts from (``define`` with the same key), its
  neighbours within ``sample_radius``; the point is checked by ``check_points`` (same margins, the
  Jacobian's conditioning) and an edge by ``check_edges`` at ``L`` points, edges longer than
  ``shortcut_max`` being invalid (as vmrrt's shortcuts: linear predictions hold over short edges). Where
  the memory has too few neighbours the reading is missing and the state invalid: the peer knows only
  what it measured (it does not explore).
* ``ompl-oracle``: the same planner checking ground truth, the calibrated user's choice: true
  features in view by ``margin_px``, no target point hidden in 3D (ray casts) and the true image hulls
  of target and obstacle ``margin_px`` apart, joint limits by ``margin_rad``, no arm contact (C MuJoCo);
  an edge at ``L`` points per ``step`` of its length.

Both seed OMPL's random generators from the trial's seed and stop after ``max_rounds * batch``
validity queries (vmrrt's sample budget) or ``time_limit`` seconds, whichever comes first (a run that
stops on the count is reproducible); the path is simplified by OMPL's ``PathSimplifier``
(``reduceVertices`` then ``collapseCloseVertices``, ``SIMPLIFY_STEPS`` steps each, one motion check a
step: a bounded, reproducible cost) and each segment cut into steps of at most ``settings.step``.

References:
  I. A. Sucan, M. Moll, L. E. Kavraki, *The Open Motion Planning Library*, IEEE RAM 2012;
  J. J. Kuffner, S. M. LaValle, *RRT-Connect*, ICRA 2000.
"""

from __future__ import annotations

import functools
import math
import time

import jax
import numpy as np

from vmrrt.app.db import Status
from vmrrt.app.worlds import resolve_scene, world_for
from vmrrt.model_free.estimate import estimate_jacobians
from vmrrt.model_free.geometry import border_distance, signed_distance
from vmrrt.model_free.planner.plan import Plan
from vmrrt.model_free.planner.problem import define
from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.validity import check_edges, check_points

PEERS = ("ompl-rrtconnect", "ompl-oracle")
SIMPLIFY_STEPS = 100  # steps of each of OMPL's two vertex-removing simplifications
CHUNK = 64  # ground-truth checks of several states run in batches padded to CHUNK (one compiled shape)


def _ompl():
    try:
        from ompl import base as ob, geometric as og, util as ou
    except ImportError:
        raise ValueError("the OMPL peers need OMPL's Python bindings: pip install 'vmrrt[bench]'") from None
    return ob, og, ou


class ModelFreeValidity:
    """vmrrt's model-free validity of single states and edges, from a fixed memory (``ompl-rrtconnect``)."""

    def __init__(self, spec, memory, settings: PlannerSettings, key):
        self.spec, self.memory, self.st, self.key = spec, memory, settings, key
        self.checks = 0

    def predict(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Readings, Jacobians and usable estimates at states (B, nq): (B, ny), (B, ny, nq), (B,)."""
        st = self.st
        e = estimate_jacobians(self.memory, np.asarray(q, np.float32), k=st.k, estimator=st.estimator,
                               radius=st.sample_radius, key=self.key, max_cond=st.max_cond, n_subsets=st.n_subsets,
                               n_iter=st.n_iter)
        return np.asarray(e.y_pred), np.asarray(e.J), ~np.asarray(e.degenerate)

    def _points(self, q):
        y, J, ok = self.predict(q)
        st = self.st
        pv = check_points(self.spec, q, y, J=J, margin_px=st.margin_px,
                          margin_rad=st.margin_rad, min_singular=st.min_singular)
        return np.asarray(pv.valid) & ok & np.all(np.isfinite(y[:, : self.spec.ns]), axis=1)

    def state(self, q: np.ndarray) -> bool:
        self.checks += 1
        return bool(self._points(q[None])[0])

    def motion(self, qa: np.ndarray, qb: np.ndarray) -> bool:
        self.checks += 1
        st = self.st
        if np.linalg.norm(qb - qa) > st.shortcut_max:  # linear predictions hold over short edges only
            return False
        return self._edge(qa, qb)

    def warm(self, qa: np.ndarray, qb: np.ndarray) -> None:
        """Compiles the state and edge checks (not counted)."""
        self._points(qa[None])
        self._edge(qa, qb)

    def _edge(self, qa: np.ndarray, qb: np.ndarray) -> bool:
        st = self.st
        y, J, ok = self.predict(np.stack([qa, qb]))
        if not (ok.all() and np.all(np.isfinite(y[:, : self.spec.ns]))):
            return False
        ev = check_edges(self.spec, qa[None], y[:1], J[:1], qb[None], y[1:], J[1:], L=st.L, margin_px=st.margin_px,
                         margin_rad=st.margin_rad, min_singular=st.min_singular, singular=True)
        return bool(np.asarray(ev.valid)[0])

    def waypoints(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted readings and Jacobians of a path (K, nq): (K, ny), (K, ny, nq)."""
        y, J, _ = self.predict(pad_rows(q))
        return y[: len(q)], J[: len(q)]


@functools.partial(jax.jit, static_argnums=1)
def _clearance(y: jax.Array, ntarget: int) -> jax.Array:
    """Signed image distance between the target and obstacle hulls of readings (B, ny) -> (B,), px."""
    pts = y.reshape(len(y), -1, 2)
    return jax.vmap(signed_distance)(pts[:, :ntarget], pts[:, ntarget:])


class OracleValidity:
    """Ground-truth validity (``ompl-oracle``): true features, 3D occlusion, joint limits, contacts."""

    def __init__(self, world, settings: PlannerSettings):
        self.world, self.st, self.spec = world, settings, world.spec
        self.checks = 0
        nt = self.spec.ntarget
        self._clearance = (lambda y: _clearance(y, nt)) if self.spec.nobstacle else (lambda y: np.full(len(y), np.inf))

    def _points(self, q: np.ndarray) -> np.ndarray:
        """Valid flags of states (B, nq) -> (B,); one state alone, more in batches padded to ``CHUNK`` (two
        compiled shapes)."""
        q = np.asarray(q, np.float32)
        if len(q) > CHUNK:
            return np.concatenate([self._points(q[i:i + CHUNK]) for i in range(0, len(q), CHUNK)])
        n = len(q)
        size = 1 if n == 1 else CHUNK
        return self._points_padded(np.concatenate([q, np.repeat(q[-1:], size - n, axis=0)]))[:n]

    def _points_padded(self, q: np.ndarray) -> np.ndarray:
        spec, st = self.spec, self.st
        y = np.asarray(self.world.features(q))
        s = y[:, : spec.ns].reshape(len(q), spec.ntarget, 2)
        with np.errstate(invalid="ignore"):
            fov = np.where(np.isfinite(s).all(-1), border_distance(s, spec.image_size), -np.inf).min(axis=1)
        hidden = np.asarray(self.world.occlusion(q)[1])[:, : spec.ntarget].any(axis=1)
        lo, hi = (np.asarray(v) for v in spec.limits)
        joint = np.minimum(q - lo, hi - q).min(axis=1)
        clear = np.asarray(self._clearance(y))
        ok = (fov >= st.margin_px) & ~hidden & (clear >= st.margin_px) & (joint >= st.margin_rad)
        if ok.any():
            ok[ok] = ~self.world.contacts(q[ok])
        return ok

    def state(self, q: np.ndarray) -> bool:
        self.checks += 1
        return bool(self._points(q[None])[0])

    def motion(self, qa: np.ndarray, qb: np.ndarray) -> bool:
        self.checks += 1
        st = self.st  # L points per step of the planner, however long the edge (simplified paths shortcut far)
        n = max(st.L, int(math.ceil((st.L - 1) * np.linalg.norm(qb - qa) / st.step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(self._points(qa + t * (qb - qa)).all())

    def warm(self, qa: np.ndarray, qb: np.ndarray) -> None:
        """Compiles the state and edge checks (not counted)."""
        self._points(qa[None])
        self._points(np.stack([qa, qb]))

    def waypoints(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True readings and Jacobians of a path (K, nq): (K, ny), (K, ny, nq)."""
        qp = pad_rows(np.asarray(q, np.float32))
        return np.asarray(self.world.features(qp))[: len(q)], np.asarray(self.world.jacobian(qp))[: len(q)]


def interpolate(q: np.ndarray, step: float) -> np.ndarray:
    """A path's states (K, nq) with each segment cut into equal steps of at most ``step`` -> (K', nq)."""
    out = [q[:1]]
    for a, b in zip(q[:-1], q[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step * (1 - 1e-9))))
        out.append(a + np.arange(1, n + 1)[:, None] / n * (b - a))
    return np.concatenate(out).astype(np.float32)


def _edge_margins(spec, q, y, J, st) -> tuple[np.ndarray, np.ndarray]:
    if len(q) < 2:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    y = np.where(np.isfinite(y), y, np.nan)
    n = len(q) - 1
    a = [pad_rows(np.asarray(x[:-1])) for x in (q, y, J)]
    b = [pad_rows(np.asarray(x[1:])) for x in (q, y, J)]
    ev = check_edges(spec, *a, *b, L=st.L, margin_px=st.margin_px, margin_rad=st.margin_rad,
                     min_singular=st.min_singular)
    return np.asarray(ev.fov_margin, np.float32)[:n], np.asarray(ev.occlusion_margin, np.float32)[:n]


def pad_rows(x: np.ndarray) -> np.ndarray:
    """``x`` (n, ...) padded with copies of its last row to a multiple of ``CHUNK`` rows (few compiled shapes)."""
    size = max(CHUNK, -(-len(x) // CHUNK) * CHUNK)
    return np.concatenate([x, np.repeat(x[-1:], size - len(x), axis=0)])


def plan_ompl(scene, planner: str, *, seed: int = 0, outlier_ratio: float = 0.0, noise_px: float = 0.0,
              settings: PlannerSettings | None = None, time_limit: float = 30.0) -> tuple[Plan, dict]:
    """Plans with OMPL's RRTConnect on a simulated scene, checked model-free or by ground truth.

    Args:
      scene:          a ``Scene`` or a scene path
      planner:        "ompl-rrtconnect" (vmrrt's model-free validity) or "ompl-oracle" (ground truth)
      seed:           the trial's seed: the same teaching and memory as ``vmrrt.plan``, and OMPL's RNG
      outlier_ratio, noise_px: the camera's
      settings:       ``PlannerSettings`` (margins, k, estimator, fit_radius, L, step, budgets)
      time_limit:     seconds of planning at most

    Returns:
      (``Plan`` with waypoints (K, nq), predicted (or true) readings and Jacobians,
       {"collision_checks", "simplification_time", "status"} for the database row).
    """
    if planner not in PEERS:
        raise ValueError(f"unknown OMPL peer {planner!r}; expected one of {PEERS}")
    ob, og, ou = _ompl()
    st = settings or PlannerSettings()
    sc = resolve_scene(scene)
    spec = sc.spec
    start_q, goal_q = (np.asarray(v, np.float64) for v in (sc.start_q, sc.goal_q))
    t_compile = time.perf_counter()
    measurements = exploratory = 0
    if planner == "ompl-rrtconnect":
        world = world_for(sc, noise_px, outlier_ratio)
        problem = define(jax.random.fold_in(jax.random.key(int(seed)), 0), world.observer(), spec, sc.start_q, sc.goal_q, st)
        check = ModelFreeValidity(spec, problem.memory, st, jax.random.fold_in(jax.random.key(int(seed)), 2))
        measurements, exploratory = problem.measurements, problem.exploratory_motions
    else:
        check = OracleValidity(world_for(sc), st)
    check.warm(start_q, goal_q)  # compilation, timed apart
    start_ok, goal_ok = check.state(start_q), check.state(goal_q)
    check.checks = 0
    compile_s = time.perf_counter() - t_compile

    def empty(status: Status, reason: str) -> tuple[Plan, dict]:
        plan = Plan(q=np.zeros((0, spec.nq), np.float32), s=np.zeros((0, spec.ns), np.float32),
                    o=np.zeros((0, spec.ny - spec.ns), np.float32), J=np.zeros((0, spec.ny, spec.nq), np.float32),
                    solved=False, failure_reason=reason, scene=sc.name, seed=int(seed), measurements=measurements,
                    exploratory_motions=exploratory, compile_time_s=compile_s)
        return plan, {"status": int(status)}

    if not start_ok:
        return empty(Status.INVALID_START, f"{planner}: the start is invalid")
    if not goal_ok:
        return empty(Status.INVALID_GOAL, f"{planner}: the goal is invalid")

    space = ob.RealVectorStateSpace(spec.nq)
    bounds = ob.RealVectorBounds(spec.nq)
    for i, (lo, hi) in enumerate(zip(*spec.limits)):
        bounds.setLow(i, float(lo))
        bounds.setHigh(i, float(hi))
    space.setBounds(bounds)
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)  # RNG.setSeed after the first plan logs an error; the new seed is taken all the same
    ou.RNG.setSeed(int(seed) + 1)  # OMPL seeds must be > 0
    ss = og.SimpleSetup(space)
    si = ss.getSpaceInformation()
    vec = lambda s: np.array([s[i] for i in range(spec.nq)], np.float64)  # noqa: E731
    ss.setStateValidityChecker(lambda s: check.state(vec(s)))

    class Motion(ob.MotionValidator):
        def checkMotion(self, a, b):
            return check.motion(vec(a), vec(b))

    motion = Motion(si)
    si.setMotionValidator(motion)
    rrt = og.RRTConnect(si)
    rrt.setRange(float(st.step))
    ss.setPlanner(rrt)
    start, goal = space.allocState(), space.allocState()
    for i in range(spec.nq):
        start[i], goal[i] = float(start_q[i]), float(goal_q[i])
    ss.setStartAndGoalStates(start, goal)
    budget = st.max_rounds * st.batch
    t0 = time.perf_counter()
    ptc = ob.PlannerTerminationCondition(lambda: check.checks >= budget or time.perf_counter() - t0 > time_limit)
    try:
        status = ss.solve(ptc)
        plan_s = time.perf_counter() - t0
        code = Status[status.getStatus().name]
        pd = ob.PlannerData(si)
        ss.getPlannerData(pd)
        states = int(pd.numVertices())
        solved = code == Status.EXACT_SOLUTION and ss.haveExactSolutionPath()
        simplify_s = None
        q = np.zeros((0, spec.nq))
        if solved:
            t1 = time.perf_counter()
            path, simplifier = ss.getSolutionPath(), og.PathSimplifier(si)
            simplifier.reduceVertices(path, SIMPLIFY_STEPS)
            simplifier.collapseCloseVertices(path, SIMPLIFY_STEPS)
            simplify_s = time.perf_counter() - t1
            q = interpolate(np.array([vec(s) for s in path.getStates()]), st.step)
    finally:
        ou.setLogLevel(level)
    checks = check.checks
    y, J = check.waypoints(q) if solved else (np.zeros((0, spec.ny), np.float32), np.zeros((0, spec.ny, spec.nq)))
    fov, occ = _edge_margins(spec, q, y, J, st) if solved else (np.zeros(0, np.float32),) * 2
    reason = "" if solved else f"{planner}: {code.name.lower()} after {checks} validity checks in {plan_s:.1f} s"
    plan = Plan(q=q, s=np.asarray(y)[:, : spec.ns].astype(np.float32), o=np.asarray(y)[:, spec.ns:].astype(np.float32),
                J=np.asarray(J, np.float32), solved=bool(solved), failure_reason=reason, scene=sc.name, seed=int(seed),
                edge_fov_margin=fov, edge_occlusion_margin=occ, tree_sizes=np.array([states, 0], np.int64),
                measurements=measurements, exploratory_motions=exploratory, plan_time_s=plan_s, compile_time_s=compile_s)
    return plan, {"collision_checks": int(checks), "simplification_time": simplify_s, "status": int(code)}


__all__ = ["ModelFreeValidity", "OracleValidity", "PEERS", "interpolate", "plan_ompl"]
