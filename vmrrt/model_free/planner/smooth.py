"""Path smoothing with optax: shorter paths that keep every predicted margin above the safety margin.

The interior waypoints move by ``delta_k`` (at most ``smooth_radius`` each, so the waypoint's own
local model ``y_k + J_k delta_k`` still predicts its readings); the end points stay. The loss is
the squared path length plus a quadratic barrier that grows when a margin predicted along an
edge (``vmrrt.model_free.validity``'s FOV, occlusion and joint margins at ``BARRIER_POINTS`` points) comes within
``smooth_buffer`` of the safety margin. The result is re-checked by the planner's own edge check
(``vmrrt.model_free.planner.shortcut.edge_checks``); smoothing is kept only when every edge passes and the
path got shorter, so it can never bring a margin below the safety margin.

The barrier samples each edge at ``BARRIER_POINTS`` (8) points, the final check at ``L`` (16).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vmrrt.model_free.planner.settings import PlannerSettings
from vmrrt.model_free.planner.shortcut import edge_checks
from vmrrt.types import Spec
from vmrrt.model_free.validity import UNBOUNDED, UNDECIDED_PX, edge_points, fov_margin, joint_margin, occlusion_margin


BARRIER_POINTS = 8  # points per edge of the barrier (at most L; the result is re-checked at L)


def path_length(q: np.ndarray) -> float:
    """Joint-space length of a polyline (K, nq), rad."""
    return float(np.sum(np.linalg.norm(np.diff(q, axis=0), axis=1)))


def _bucket(K: int) -> int:
    """Waypoint rows of the compiled optimiser: the next power of two >= K, at least 8."""
    return max(8, 1 << (K - 1).bit_length())


@functools.lru_cache(maxsize=None)
def _optimiser(spec: Spec, K: int, L: int, steps: int):
    """The jitted optimisation for one spec, waypoint bucket, edge resolution and step count.

    Paths shorter than the bucket repeat their last waypoint (zero-length edges); ``movable`` (K,)
    says which waypoints may move (the interior of the real path)."""
    lo, hi = (jnp.asarray(v, jnp.float32) for v in spec.limits)

    def margins(q, y, J, q1, y1, J1):
        """Smallest FOV, occlusion (px) and joint (rad) margins along one edge."""
        _, _, y_t, _ = edge_points(q, y, J, q1, y1, J1, L)
        q_t = q + jnp.linspace(0.0, 1.0, L)[:, None] * (q1 - q)

        def point(qq, yy):
            s, o = jnp.split(yy.reshape(spec.npts, 2), [spec.ntarget])
            occ = occlusion_margin(s, o)[0] if spec.nobstacle else jnp.asarray(1e6, qq.dtype)
            return fov_margin(s, spec.image_size), occ, joint_margin(qq, lo, hi)

        return jax.vmap(point)(q_t, y_t)

    def loss(delta, q, y, J, w):
        margin_px, margin_rad, buffer, weight = w
        qm = q + delta
        ym = y + jnp.einsum("kij,kj->ki", J, delta)
        fov, occ, jm = jax.vmap(margins)(qm[:-1], ym[:-1], J[:-1], qm[1:], ym[1:], J[1:])
        # only margins the check can decide (finite, not UNDECIDED) steer the barrier
        decided = lambda m: (m > UNDECIDED_PX / 2) & (m < UNBOUNDED / 2)  # noqa: E731
        hinge = lambda m, safe, scale: jnp.where(decided(m), jax.nn.relu((safe - m) / scale), 0.0) ** 2  # noqa: E731
        barrier = (jnp.sum(hinge(fov, margin_px + buffer, buffer)) + jnp.sum(hinge(occ, margin_px + buffer, buffer))
                   + jnp.sum(hinge(jm, 2 * margin_rad, margin_rad)))
        return jnp.sum(jnp.diff(qm, axis=0) ** 2) + weight * barrier

    def run(q, y, J, movable, w, radius, lr):
        opt = optax.adam(lr)
        delta = jnp.zeros((K, spec.nq), q.dtype)
        # NaN readings stay NaN (undelivered) through y + J delta; their gradient is masked by the margins
        y = jnp.where(jnp.isfinite(y), y, jnp.nan)

        def body(carry, _):
            d, s = carry
            g = jax.grad(loss)(d, q, y, J, w)
            g = jnp.where(jnp.isfinite(g) & movable[:, None], g, 0.0)
            u, s = opt.update(g, s, d)
            d = optax.apply_updates(d, u)
            n = jnp.linalg.norm(d, axis=1, keepdims=True)
            return (d * jnp.minimum(1.0, radius / jnp.maximum(n, 1e-12)), s), None

        (delta, _), _ = jax.lax.scan(body, (delta, opt.init(delta)), None, length=steps)
        return delta

    return jax.jit(run)


def smooth(spec: Spec, q, y, J, st: PlannerSettings) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None:
    """Smoothed waypoints, or None when smoothing would not keep every edge valid and shorten the path.

    Args:
      spec:   scene spec
      q, y, J: waypoints (K, nq), (K, ny), (K, ny, nq), their edges already checked
      st:     settings (``smooth_steps``, ``smooth_radius``, ``smooth_lr``, ``smooth_buffer``, margins, ``L``)

    Returns:
      (q, y) of the smoothed waypoints (J unchanged) and the checks of their edges, or None.
    """
    K = len(q)
    if K < 3:
        return None
    q, y, J = (np.asarray(a, np.float32) for a in (q, y, J))
    w = jnp.asarray([st.margin_px, st.margin_rad, st.smooth_buffer, st.smooth_weight], jnp.float32)
    Kb = _bucket(K)
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], Kb - K, axis=0)])  # noqa: E731
    movable = (np.arange(Kb) > 0) & (np.arange(Kb) < K - 1)
    delta = np.asarray(_optimiser(spec, Kb, min(st.L, BARRIER_POINTS), st.smooth_steps)(pad(q), pad(y), pad(J), movable, w,
                                                                   np.float32(st.smooth_radius), np.float32(st.smooth_lr)))[:K]
    if not np.all(np.isfinite(delta)):
        return None
    qs = q + delta
    ys = y + np.einsum("kij,kj->ki", J, delta)
    chk = edge_checks(spec, qs, ys, J, [(i, i + 1) for i in range(K - 1)], st)
    if not np.all(chk["valid"]) or path_length(qs) >= path_length(q):
        return None
    return qs, ys, chk


__all__ = ["smooth", "path_length"]
