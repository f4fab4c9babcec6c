"""The servo stepped frame by frame from Python, for a camera that is not a JAX function (a real one,
or a rendered one): the same control step as the jitted rollout (``servo.step``), one reading per step.

The loop stops calling the camera once the controller has stopped (goal or lost): the record after
that repeats the final step, marked ``done``, as the jitted rollout's frozen steps would (there the
camera is still read at the frozen configuration; the motion is the same).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.servo import Rollout, ServoSettings, Stop, Trace, init_state, step
from vmrrt.types import Observer, Spec


@functools.lru_cache(maxsize=8)
def _step(settings: ServoSettings, spec: Spec):
    return jax.jit(functools.partial(step, settings, spec))


def host_rollout(observer: Observer, spec: Spec, settings: ServoSettings, horizon: int, key, q0, plan_s, plan_J,
                 n_wp, plan_q=None) -> Rollout:
    """``horizon`` control steps of one robot in closed loop with a host ``observer``.

    Args:
      observer: the camera, ``(key, q (1, nq)) -> y (1, ny)`` (numpy in and out)
      spec:     the scene's data sheet
      settings: ``ServoSettings``
      horizon:  T
      key:      PRNG key of this rollout's measurements (passed to the camera, step t folds in t)
      q0:       start joint angles, rad                                   (nq,)
      plan_s:   image waypoints, padded                                   (Kmax, ns)
      plan_J:   Jacobian estimates of the target rows                     (Kmax, ns, nq)
      n_wp:     number of real waypoints (>= 1)
      plan_q:   joint waypoints, padded; None: image only                  (Kmax, nq)

    Returns:
      ``Rollout`` with its ``Trace`` (unbatched), as ``servo.rollout`` returns it.
    """
    if horizon < 1:
        raise ValueError(f"servo horizon must be >= 1 step, got {horizon}")
    run = _step(settings, spec)
    q0 = jnp.asarray(q0, jnp.float32)
    plan_s, plan_J = jnp.asarray(plan_s, jnp.float32), jnp.asarray(plan_J, jnp.float32)
    plan_q = None if plan_q is None else jnp.asarray(plan_q, jnp.float32)
    n_wp = jnp.int32(n_wp)
    state = init_state(settings, q0, plan_s[0], plan_J[0])
    state = state.replace(wp=jnp.minimum(1, n_wp - 1).astype(jnp.int32))
    first, rec = -1, []
    for t in range(horizon):
        q = np.asarray(state.q)
        if rec and int(state.stop) != Stop.RUNNING:  # stopped before step t: frozen, no frame taken
            rec.append((q,) + rec[-1][1:6] + (True,))
            continue
        y = np.asarray(observer(jax.random.fold_in(key, t), q[None]), np.float32)
        if y.shape != (1, spec.ny):
            raise ValueError(f"the observer returned readings of shape {y.shape} for one configuration, expected (1, {spec.ny})")
        state_new, (s, trusted, wp, e_max, noise, done) = run(plan_s, plan_J, n_wp, state, jnp.asarray(y[0]), plan_q)
        if first < 0 and not bool(done) and int(jnp.sum(trusted)) < settings.min_points:
            first = t
        rec.append((q, np.asarray(s), np.asarray(trusted), int(wp), float(e_max), np.asarray(noise), bool(done)))
        state = state_new
    qs, s, trusted, wp, err, noise, done = (np.stack([r[i] for r in rec]) for i in range(7))
    trace = Trace(q=np.concatenate([qs, np.asarray(state.q)[None]]), s=s, trusted=trusted, wp=wp, error=err, noise=noise,
                  done=done)
    return Rollout(q=np.asarray(state.q), stop=np.asarray(state.stop), steps=np.asarray(state.steps),
                   wp=np.asarray(state.wp), first_short=np.asarray(first), noise=np.asarray(state.noise), trace=trace)


__all__ = ["host_rollout"]
