"""Path smoothing with optax: shorter paths that keep every predicted margin above the safety margin.

The interior waypoints move by ``delta_k`` (at most ``smooth_radius`` each, so the waypoint's own
local model ``y_k + J_k delta_k`` still predicts its readings); the end points stay. The loss is
the squared path length plus a quadratic barrier that grows when a margin predicted along an
edge (``vmrrt.model_free.validity``'s FOV, occlusion and joint margins at ``BARRIER_POINTS`` points) comes within
``smooth_buffer`` of the safety margin. The result is re-checked at ``L`` points
(``vmrrt.model_free.planner.finish``); smoothing is kept only when every edge passes and the path got
shorter, so it can never bring a margin below the safety margin.

The barrier samples each edge at ``BARRIER_POINTS`` (8) points, the final check at ``L`` (16).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vmrrt.model_free.geometry import signed_distance_cheap_grad
from vmrrt.types import Spec
from vmrrt.model_free.validity import UNBOUNDED, UNDECIDED_PX, edge_points, fov_margin, joint_margin, occlusion_margin


BARRIER_POINTS = 8  # points per edge of the barrier (at most L; the result is re-checked at L)


def path_length(q: np.ndarray) -> float:
    """Joint-space length of a polyline (K, nq), rad."""
    return float(np.sum(np.linalg.norm(np.diff(q, axis=0), axis=1)))


def _distance_grad(s, o):
    """Zero, with the gradient of the hull distance of ``s`` and ``o`` (``signed_distance_cheap_grad``)."""
    g = signed_distance_cheap_grad(s, o)
    return g - jax.lax.stop_gradient(g)


def descent(spec: Spec, K: int, L: int, steps: int):
    """``run(q, y, J, movable, w, radius, lr) -> delta`` (K, nq): the optimisation of one path (pure, to jit or vmap).

    ``K`` waypoint slots (a shorter path repeats its last waypoint: zero-length edges), ``L``
    barrier points per edge, ``steps`` Adam steps; ``movable`` (K,) says which waypoints may move
    (the interior of the real path); ``w`` is ``(margin_px, margin_rad, smooth_buffer, smooth_weight)``."""
    lo, hi = (jnp.asarray(v, jnp.float32) for v in spec.limits)

    def margins(q, y, J, q1, y1, J1):
        """Smallest FOV, occlusion (px) and joint (rad) margins along one edge."""
        _, _, y_t, _ = edge_points(q, y, J, q1, y1, J1, L)
        q_t = q + jnp.linspace(0.0, 1.0, L)[:, None] * (q1 - q)

        def point(qq, yy):
            s, o = jnp.split(yy.reshape(spec.npts, 2), [spec.ntarget])
            # the margin's value; its gradient through the hull distance's winning axis only (the same, cheaper)
            occ = (jax.lax.stop_gradient(occlusion_margin(s, o)[0]) + _distance_grad(s, o) if spec.nobstacle
                   else jnp.asarray(1e6, qq.dtype))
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

    return run


__all__ = ["descent", "path_length", "BARRIER_POINTS"]
