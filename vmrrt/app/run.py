"""``vmrrt.run``: plan (or load, or skip for the direct baseline), execute R servo rollouts, grade them.

The result's ``as_dict()`` is the public contract of ``vmrrt run --json`` (keep it stable):
the plan fields of ``Plan.as_dict()`` and ``margin_px`` (the safety margin the plan used, from
``plan.settings``; it grows with the measured noise, ``vmrrt.model_free.margin``) followed by the
execution fields (``EXECUTION_FIELDS``).

With ``direct=True`` there is no plan; its fields are filled as: ``solved`` None, ``plan_time_s``
0.0, ``waypoints`` 0, ``path_q`` and ``path_s`` empty lists, ``min_fov_margin_px`` and
``min_occlusion_margin_px`` None, ``margin_px`` None, ``measurements`` the readings the baseline took per rollout
before moving (exploration and teaching), ``outliers_detected`` None, ``exploratory_motions`` the
exploratory motions per rollout, ``failure_reason`` None.

Rollout ``i`` of ``run(seed=s)`` measures with key ``PRNGKey(s + i)``, so ``run(seed=s, rollouts=R)``
runs exactly the rollouts of seeds ``s … s + R − 1``; the planner (when planning) uses ``seed``.
Compiled functions and worlds are cached per (scene, noise, outliers, settings, horizon), the scene
by its content (``vmrrt.world.scene_key``: file and compiled model), so repeated calls in one process,
with a path or with a scene loaded again, never recompile for one shape.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.app import simulate
from vmrrt.app.worlds import LRU, observer_for, resolve_scene, world_for
from vmrrt.model_free.compile_clock import TRACES
from vmrrt.model_free.planner import Plan
from vmrrt.model_free.waypoints import repair
from vmrrt.model_free.servo import Rollout, ServoSettings, direct_start, make_rollout, pad_plan
from vmrrt.model_free.servo_host import host_rollout
from vmrrt.world.camera import World, scene_key
from vmrrt.world.grade import Grades, Outcome, grade
from vmrrt.world.scene import Scene

PLAN_FIELDS = ("scene", "seed", "solved", "plan_time_s", "waypoints", "path_q", "path_s", "min_fov_margin_px",
               "min_occlusion_margin_px", "margin_px", "measurements", "outliers_detected", "exploratory_motions", "failure_reason")
EXECUTION_FIELDS = ("executed", "success_rate", "final_error_px", "min_true_occlusion_margin_px",
                    "min_true_fov_margin_px", "failure_reasons", "occlusion_events", "joint_limit_violations")
DEFAULT_HORIZON = 600
MIN_BUCKET = 16  # smallest padded plan length
DIRECT_DELTA, DIRECT_REPEATS = 0.02, 9  # exploratory motion (rad) and readings per configuration of the baseline


@dataclasses.dataclass(frozen=True)
class Trajectories:
    """Executed trajectories of R rollouts (numpy; step t measures at ``q[:, t]``).

    Attributes:
      q:          true joint angles, q[:, 0] the start                      (R, T+1, nq)
      s_true:     true target features                                      (R, T+1, ns)
      s_measured: target features as delivered to the controller (NaN: none) (R, T, ns)
      trusted:    target points the controller trusted                      (R, T, nt)
      hidden:     target points truly hidden                                (R, T+1, nt)
      wp:         waypoint servoed to                                       (R, T)
      done:       the rollout had stopped before step t                     (R, T)
      waypoints_s: the image waypoints executed (padded by repetition)      (R, Kmax, ns)
      first_lost: first step with fewer than ``min_points`` trusted target points (the controller lost the target), −1 (R,)
      first_occluded: first step with a target point truly hidden, −1      (R,)
    """

    q: np.ndarray
    s_true: np.ndarray
    s_measured: np.ndarray
    trusted: np.ndarray
    hidden: np.ndarray
    wp: np.ndarray
    done: np.ndarray
    waypoints_s: np.ndarray
    first_lost: np.ndarray
    first_occluded: np.ndarray


@dataclasses.dataclass(frozen=True)
class RunResult:
    """Result of ``run``: the plan's summary, per-rollout grades and executed trajectories.

    Attributes:
      plan_fields:  the plan fields of the JSON object (``PLAN_FIELDS``)
      direct:       the direct baseline ran (no plan)
      plan:         the ``Plan`` executed, or None
      grades:       ``vmrrt.world.grade.Grades`` of the rollouts, or None when nothing was executed
      stop:         the controller's ``Stop`` codes                           (R,)
      trajectories: ``Trajectories``, or None when nothing was executed
      settings:     the ``ServoSettings`` used
      horizon:      T
    """

    plan_fields: dict
    direct: bool
    plan: object | None
    grades: Grades | None
    stop: np.ndarray | None
    trajectories: Trajectories | None
    settings: ServoSettings
    horizon: int

    @property
    def executed(self) -> int:
        return 0 if self.grades is None else int(len(self.grades.outcome))

    def as_dict(self) -> dict:
        """The JSON object of ``vmrrt run --json``: ``PLAN_FIELDS`` then ``EXECUTION_FIELDS``."""
        out = {k: self.plan_fields.get(k) for k in PLAN_FIELDS}
        g = self.grades
        if g is None:
            out.update(executed=0, success_rate=0.0, final_error_px=None, min_true_occlusion_margin_px=None,
                       min_true_fov_margin_px=None, failure_reasons={}, occlusion_events=0, joint_limit_violations=0)
            return out
        counts = collections.Counter(Outcome(int(o)).name for o in g.outcome if o != Outcome.SUCCESS)
        occ = float(np.min(g.min_occlusion_margin_px))
        out.update(
            executed=self.executed,
            success_rate=float(np.mean(g.success)),
            final_error_px=_finite(np.median(g.final_error_px)),
            min_true_occlusion_margin_px=_finite(occ),
            min_true_fov_margin_px=_finite(np.min(g.min_fov_margin_px)),
            failure_reasons={name: int(counts[name]) for name in sorted(counts)},
            occlusion_events=int(np.sum(g.first_occluded >= 0)),
            joint_limit_violations=int(np.sum(g.first_joint_limit >= 0)),
        )
        return out


def _finite(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


_ROLLOUTS = LRU(32)


def _world_key(world: World) -> tuple:
    """(scene key, noise, outlier ratio): what makes two worlds measure alike."""
    return scene_key(world.scene), world.noise_px, world.outlier_ratio


def direct_inputs(world: World, keys: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The direct baseline's 2-waypoint plans for rollout keys (R, 2): (plan_s (R, 2, ns), plan_J (R, 2, ns, nq))."""
    return _direct_fn(world)(keys)


def _rollout_fn(world: World, settings: ServoSettings, horizon: int, shared: bool):
    """The jitted rollout of (scene, noise, outliers, settings, horizon, shared plan), compiled once per process."""
    return _ROLLOUTS.get((_world_key(world), settings, int(horizon), bool(shared)),
                         lambda: make_rollout(world.observer(), world.spec, settings, horizon, record=True, shared_plan=shared))


def _direct_fn(world: World):
    """The direct-baseline inputs of a world: ``keys (R,) -> (plan_s, plan_J)``, one program for every world of a scene
    and of its variants (the observer, start and goal are arguments)."""
    sc, obs = world.scene, world.observer()
    start, goal = jnp.asarray(sc.start_q, jnp.float32), jnp.asarray(sc.goal_q, jnp.float32)
    return lambda keys: _direct_program(sc.spec)(obs, start, goal, keys)


@functools.lru_cache(maxsize=8)
def _direct_program(spec):
    def batch(obs, start, goal, keys):
        TRACES["direct"] += 1
        one = lambda key: direct_start(jax.random.fold_in(key, 1), obs, spec, start, goal,  # noqa: E731
                                       delta=DIRECT_DELTA, repeats=DIRECT_REPEATS)
        return jax.vmap(one)(keys)

    return jax.jit(batch)


def servo_waypoints(plan, ns: int) -> np.ndarray:
    """The image waypoints the servo follows: the plan's target readings (K, ns), outlier readings replaced from their
    neighbours' predictions (``vmrrt.model_free.waypoints.repair``; a plan of fewer than 3 waypoints as it is)."""
    s = np.asarray(plan.s, np.float32)[:, :ns]
    if len(s) < 3 or not np.all(np.isfinite(s)):
        return s  # pad_plan names a NaN waypoint
    return repair(np.asarray(plan.q), s, np.asarray(plan.J)[:, :ns])[0]


def plan_bucket(K: int) -> int:
    """Padded plan length: the next power of two >= max(K, MIN_BUCKET), so plans of similar length share a compilation."""
    return max(MIN_BUCKET, 1 << max(0, int(K) - 1).bit_length())


def horizon_for(K: int) -> int:
    """Control steps for a plan of K waypoints: ``DEFAULT_HORIZON`` per ``MIN_BUCKET`` waypoints of its padded length
    (600 up to 16 waypoints, 1200 up to 32, 2400 up to 64), so a long plan is not cut off for want of steps while
    plans of one bucket still share a compilation. The direct baseline (no plan) gets ``DEFAULT_HORIZON``."""
    return DEFAULT_HORIZON * (plan_bucket(K) // MIN_BUCKET)


def _check_horizon(horizon) -> None:
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1):
        raise ValueError(f"horizon must be an integer >= 1 step (or None: from the plan's length), got {horizon!r}")


def rollout_keys(seed: int, rollouts: int) -> jax.Array:
    """Keys of rollouts ``seed … seed + rollouts − 1``: (R, 2) uint32."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(seed, seed + rollouts))


def run(scene, *, seed: int = 0, outlier_ratio: float = 0.0, noise_px: float = 0.0, rollouts: int = 1,
        direct: bool = False, plan=None, horizon: int | None = None, settings: ServoSettings | None = None,
        estimator: str | None = None, margin_px: float | None = None, planner_settings=None,
        camera: str = "simulated") -> RunResult:
    """Plans (or loads ``plan``, or skips with ``direct``), executes ``rollouts`` UVS rollouts, grades them.

    Args:
      scene:            a ``Scene`` or the path of an MJCF scene
      seed:             planner seed; rollout i measures with seed + i
      outlier_ratio:    fraction of corrupted camera readings, in [0, 1]
      noise_px:         Gaussian pixel noise of the camera, px
      rollouts:         R >= 1 rollouts (noise seeds) of the same plan, executed in one call
      direct:           run the direct UVS baseline (exploratory motions at the start, straight to s*)
      plan:             a ``Plan``, or the path of a saved plan (``Plan.load``); None plans one
      horizon:          control steps per rollout T (None: ``horizon_for`` the plan's length; ``DEFAULT_HORIZON``
                        for the direct baseline)
      settings:         ``ServoSettings`` (None: defaults); the servo is never told ``noise_px``, it measures it
      estimator, margin_px, planner_settings: passed to ``vmrrt.plan`` when planning
      camera:           "simulated" (the world's measurement model; rollouts batched in one jitted call)
                        or "rendered" (MuJoCo renders every frame, a tracker finds the markers; the
                        servo is stepped from Python, one rollout after the other; no noise or outliers)

    Returns:
      ``RunResult``; ``as_dict()`` gives the JSON object of ``vmrrt run``.

    References:
      Shademan & Jägersand (plan, then servo along it); Jägersand et al., ICRA 1997 (UVS).
    """
    if not isinstance(rollouts, (int, np.integer)) or rollouts < 1:
        raise ValueError(f"rollouts must be an integer >= 1, got {rollouts!r}")
    _check_horizon(horizon)
    if direct and plan is not None:
        raise ValueError("direct=True runs the baseline without a plan; do not pass plan as well")
    sc = resolve_scene(scene)
    world = world_for(sc, noise_px, outlier_ratio)  # validates noise and outliers
    rendered = observer_for(sc, camera, noise_px, outlier_ratio) if camera != "simulated" else None
    settings = ServoSettings() if settings is None else settings
    spec, R = sc.spec, int(rollouts)
    keys = rollout_keys(int(seed), R)
    q0 = jnp.tile(jnp.asarray(sc.start_q, jnp.float32), (R, 1))

    if direct:
        ps, pJ = direct_inputs(world, keys) if rendered is None else _direct_host(rendered, sc, keys)
        if not (np.all(np.isfinite(np.asarray(ps))) and np.all(np.isfinite(np.asarray(pJ)))):
            bad = np.flatnonzero(~np.isfinite(np.asarray(ps)).all(axis=(1, 2)))
            raise ValueError(f"the direct baseline could not see the whole target at start or goal (rollouts {bad.tolist()[:5]})")
        horizon = DEFAULT_HORIZON if horizon is None else horizon
        per = 2 * spec.nq + 1
        plan_fields = dict(scene=sc.name, seed=int(seed), solved=None, plan_time_s=0.0, waypoints=0, path_q=[],
                           path_s=[], min_fov_margin_px=None, min_occlusion_margin_px=None,
                           measurements=DIRECT_REPEATS * (per + 1), outliers_detected=None,
                           exploratory_motions=DIRECT_REPEATS * 2 * spec.nq, failure_reason=None)
        if rendered is None:
            r = _rollout_fn(world, settings, int(horizon), False)(keys, q0, ps, pJ, jnp.full(R, 2, jnp.int32))
        else:
            r = _host_rollouts(rendered, spec, settings, int(horizon), keys, q0, ps, pJ, np.full(R, 2), None)
        waypoints_s = np.asarray(ps)
        the_plan = None
    else:
        the_plan = _get_plan(sc, plan, seed=seed, outlier_ratio=outlier_ratio, noise_px=noise_px,
                             estimator=estimator, margin_px=margin_px, settings=planner_settings, camera=camera)
        plan_fields = dict(the_plan.as_dict())
        plan_fields["margin_px"] = (getattr(the_plan, "settings", None) or {}).get("margin_px")
        if not bool(the_plan.solved):
            return RunResult(plan_fields, False, the_plan, None, None, None, settings,
                             DEFAULT_HORIZON if horizon is None else int(horizon))
        q_plan = np.asarray(the_plan.q)
        if q_plan.ndim != 2 or q_plan.shape[1] != spec.nq:
            raise ValueError(f"plan joint waypoints have shape {q_plan.shape}; the scene has nq = {spec.nq}")
        K = len(q_plan)
        horizon = horizon_for(K) if horizon is None else horizon
        s, J, K = pad_plan(servo_waypoints(the_plan, spec.ns), np.asarray(the_plan.J), plan_bucket(K))
        if not np.all(np.isfinite(q_plan)):
            raise ValueError("plan joint waypoints must be finite (NaN in a waypoint's q)")
        pq = q_plan.astype(np.float32)[np.minimum(np.arange(len(s)), K - 1)]  # padded like s and J
        if rendered is None:
            r = _rollout_fn(world, settings, int(horizon), True)(keys, q0, jnp.asarray(s), jnp.asarray(J), jnp.int32(K),
                                                                 jnp.asarray(pq))
        else:
            r = _host_rollouts(rendered, spec, settings, int(horizon), keys, q0, np.broadcast_to(s, (R,) + s.shape),
                               np.broadcast_to(J, (R,) + J.shape), np.full(R, K), np.broadcast_to(pq, (R,) + pq.shape))
        waypoints_s = np.broadcast_to(s, (R,) + s.shape)

    return _graded(world, r, plan_fields, bool(direct), the_plan, waypoints_s, settings, int(horizon))


def _direct_host(camera, scene: Scene, keys) -> tuple[np.ndarray, np.ndarray]:
    """The direct baseline's inputs through a host camera, rollout by rollout: (R, 2, ns), (R, 2, ns, nq)."""
    out = [direct_start(jax.random.fold_in(k, 1), camera, scene.spec, scene.start_q, scene.goal_q,
                        delta=DIRECT_DELTA, repeats=DIRECT_REPEATS) for k in keys]
    return np.stack([np.asarray(a) for a, _ in out]), np.stack([np.asarray(b) for _, b in out])


def _host_rollouts(camera, spec, settings, horizon, keys, q0, plan_s, plan_J, n_wp, plan_q) -> Rollout:
    """R rollouts stepped from Python through a host camera, stacked as the jitted call returns them."""
    rs = [host_rollout(camera, spec, settings, horizon, keys[i], q0[i], plan_s[i], plan_J[i], int(n_wp[i]),
                       None if plan_q is None else plan_q[i]) for i in range(len(keys))]
    return jax.tree.map(lambda *a: np.stack(a), *rs)


def execute_plans(scene, plans, *, seeds, noise_px: float = 0.0, outlier_ratio: float = 0.0,
                  horizon: int | None = None, settings: ServoSettings | None = None) -> tuple[Grades, Rollout]:
    """Executes several solved plans in one batched rollout call: rollout i runs ``plans[i]`` with key ``PRNGKey(seeds[i])``.

    Plans are padded to one common length (``plan_bucket`` of the longest), so B plans of any lengths
    compile once per bucket and batch size.

    Args:
      scene:         a ``Scene`` or the path of an MJCF scene
      plans:         B solved ``Plan`` objects (repeat a plan to run it with several seeds)
      seeds:         B rollout seeds                                              (B,)
      noise_px, outlier_ratio: the camera
      horizon:       control steps per rollout T (None: ``horizon_for`` the longest plan)
      settings:      ``ServoSettings`` (None: defaults)

    Returns:
      (``Grades`` (B,), ``Rollout`` (B,), with its trace)
    """
    _check_horizon(horizon)
    plans, seeds = list(plans), np.asarray(seeds, np.int64).reshape(-1)
    if len(plans) == 0 or len(plans) != len(seeds):
        raise ValueError(f"execute_plans needs B >= 1 plans and as many seeds, got {len(plans)} plans and {len(seeds)} seeds")
    unsolved = [i for i, p in enumerate(plans) if not bool(p.solved)]
    if unsolved:
        raise ValueError(f"execute_plans runs solved plans only; plans {unsolved[:5]} are not solved")
    sc = resolve_scene(scene)
    world = world_for(sc, noise_px, outlier_ratio)
    settings = ServoSettings() if settings is None else settings
    ns = sc.spec.ns
    kmax = plan_bucket(max(len(p.q) for p in plans))
    horizon = horizon_for(kmax) if horizon is None else horizon
    padded = [pad_plan(servo_waypoints(p, ns), np.asarray(p.J), kmax) for p in plans]
    s = np.stack([x[0] for x in padded])
    J = np.stack([x[1] for x in padded])
    n = np.array([x[2] for x in padded], np.int32)
    pq = np.stack([np.asarray(p.q, np.float32)[np.minimum(np.arange(kmax), len(p.q) - 1)] for p in plans])
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    q0 = jnp.tile(jnp.asarray(sc.start_q, jnp.float32), (len(plans), 1))
    r = _rollout_fn(world, settings, int(horizon), False)(keys, q0, jnp.asarray(s), jnp.asarray(J), jnp.asarray(n),
                                                          jnp.asarray(pq))
    return grade(world, np.asarray(r.trace.q), np.asarray(r.stop), np.asarray(r.steps)), r


def _graded(world, r: Rollout, plan_fields, direct, the_plan, waypoints_s, settings, horizon) -> RunResult:
    tr = r.trace
    q = np.asarray(tr.q)
    stop = np.asarray(r.stop)
    g = grade(world, q, stop, np.asarray(r.steps))
    traj = Trajectories(q=q, s_true=g.s_true, s_measured=np.asarray(tr.s), trusted=np.asarray(tr.trusted),
                        hidden=g.hidden, wp=np.asarray(tr.wp), done=np.asarray(tr.done), waypoints_s=waypoints_s,
                        first_lost=np.asarray(r.first_short), first_occluded=g.first_occluded)
    return RunResult(plan_fields, direct, the_plan, g, stop, traj, settings, horizon)


def _get_plan(scene: Scene, plan, **kw):
    """The plan to execute: a Plan as given, a saved one loaded, or a new one from ``vmrrt.plan``."""
    if plan is not None and not isinstance(plan, (str, os.PathLike)):
        for name in ("q", "s", "J", "solved", "as_dict"):
            if not hasattr(plan, name):
                raise ValueError(f"plan must be a vmrrt Plan (or a path to one); it has no {name!r}")
        return plan
    if plan is not None:
        return Plan.load(os.fspath(plan))
    kw = {k: v for k, v in kw.items() if v is not None}
    return simulate.plan(scene, **kw)


__all__ = ["EXECUTION_FIELDS", "PLAN_FIELDS", "RunResult", "Trajectories", "direct_inputs", "execute_plans", "horizon_for", "plan_bucket", "resolve_scene",
           "rollout_keys", "run", "world_for"]
