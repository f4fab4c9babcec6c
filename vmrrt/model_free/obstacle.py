"""Obstacle points a camera did not deliver, predicted from the data where it did (issue 20).

When the obstacle is near the camera its corners often leave the image, and with fewer than
three delivered points the image-space occlusion test (``vmrrt.model_free.validity``) cannot
decide. The data still knows where they are: for each obstacle point, the ``k`` nearest memory
samples that delivered it give a local affine model ``o_i ≈ o_i(q) + J_i dq`` (a robust fit,
``vmrrt.model_free.jacobian.fit``), whose intercept is the prediction at the query, inside the
image or beyond its border. Its uncertainty grows with the fit's residual scale and with how far
the query lies from the data, measured in the image:

    sigma_i = kappa * scale_i + gamma * T_i,    T_i = |J_i (q - c_i)|

``c_i``: the neighbours' centroid in joint space, so ``T_i`` is how far (px) the model moves the
point from where the data saw it. The affine model's error beyond its data comes from the
curvature of the projection, and grows with that travel (measured on the flagship: the error
stays below ``0.5 T`` for 90 % of predictions, so ``gamma = GAMMA`` is a wide disc). A point with
fewer than ``nq + 1`` such neighbours within ``radius``, or whose ``sigma`` passes ``max_sigma``,
is not predicted (it stays NaN: with fewer than three known points occlusion stays undecidable).

``fill`` writes the predictions into a reading where the camera delivered nothing; the
validity test then takes each predicted point as a disc of radius ``sigma`` (``o_sigma``).

Kernels are for one query; ``predict_obstacle`` is the batched, jitted entry point.

References:
  A. Shademan, M. Jagersand, Robust sampling-based planning for vision-based control
  (occupied space decided in the image); A. Shademan, A.-M. Farahmand, M. Jagersand,
  Robust Jacobian estimation for uncalibrated visual servoing, ICRA 2010.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from vmrrt.model_free.geometry import border_distance, delivered
from vmrrt.model_free.jacobian import fit
from vmrrt.model_free.memory import Memory, knn

KAPPA = 0.5  # sigma in units of the fit's residual scale
GAMMA = 0.02  # sigma per px of the point's travel from its data (experiments/occlusion_recall.py)
MAX_SIGMA_PX = 200.0  # larger uncertainty: no prediction
K = 16  # neighbours per point's fit
RADIUS = 0.8  # rad; farthest neighbour that takes part


def predict_points(key, dq, y, valid, o_query, i, estimator="tukey", kappa=KAPPA, gamma=GAMMA):
    """Point ``i``'s prediction at the query from neighbours that delivered it (unbatched kernel).

    Every obstacle point is fitted on the same neighbours; the prediction is the better of the
    absolute one (``o_i``'s intercept, travel ``|J_i c|``) and the relative ones through each
    point ``j`` the query delivered (``o_j(query) + o_i - o_j`` at the intercepts, travel
    ``|(J_i - J_j) c|``): the points of one obstacle move together, so their offsets change far
    less than their positions, and the model of an offset extrapolates far better.

    Args:
      key:     PRNG key of the robust start
      dq:      neighbours' joint offsets from the query, rad            (K, nq)
      y:       their readings of the obstacle points, px                (K, 2 nob)
      valid:   the neighbour is real                                    (K,)
      o_query: the query's own obstacle readings, NaN = not delivered   (nob, 2)
      i:       the point predicted (an int, or traced)

    Returns:
      prediction (2,), sigma () px, ok () (>= nq + 1 neighbours)
    """
    f = fit(key, dq, y, valid, estimator=estimator)
    nob = o_query.shape[0]
    w = valid.astype(dq.dtype)
    c = jnp.sum(w[:, None] * dq, 0) / jnp.maximum(jnp.sum(w), 1.0)  # the data's centroid, from the query
    J = f.J.reshape(nob, 2, -1)
    y0 = f.y0.reshape(nob, 2)
    sig_abs = kappa * f.scale[i] + gamma * jnp.linalg.norm(J[i] @ c)
    rel_ok = f.point_ok & delivered(o_query) & (jnp.arange(nob) != i)
    sig_rel = kappa * (f.scale[i] + f.scale) + gamma * jnp.linalg.norm((J[i][None] - J) @ c, axis=-1)
    sig_rel = jnp.where(rel_ok, sig_rel, jnp.inf)
    j = jnp.argmin(sig_rel)
    use_rel = sig_rel[j] < sig_abs
    pred = jnp.where(use_rel, jnp.where(rel_ok[j], o_query[j], 0.0) + y0[i] - y0[j], y0[i])
    return pred, jnp.minimum(sig_rel[j], sig_abs), f.point_ok[i]


def fill(spec, y, o_pred, o_sigma, ok):
    """Readings ``y`` (ny,) with the obstacle points the camera did not deliver replaced by their
    predictions where ``ok``: (y (ny,), o_sigma (nob,), 0 for delivered points, NaN for unknown).

    A prediction whose disc lies inside the image was not delivered because it is hidden (by the
    obstacle itself: inside its outline); it is left out."""
    pts = y.reshape(spec.npts, 2)
    o = pts[spec.ntarget:]
    have = delivered(o)
    inside = border_distance(o_pred, spec.image_size) > o_sigma
    use = ~have & ok & ~inside
    o = jnp.where(use[:, None], o_pred, o)
    sig = jnp.where(have, 0.0, jnp.where(use, o_sigma, jnp.nan))
    return jnp.concatenate([pts[: spec.ntarget], o]).reshape(-1), sig


@functools.partial(jax.jit, static_argnames=("spec", "k", "estimator"))
def _predict_jit(spec, memory, q, y, key, radius, kappa, gamma, max_sigma, k, estimator):
    nt = spec.ntarget
    o_query = y[:, 2 * nt:].reshape(-1, spec.nobstacle, 2)
    preds, sigs, oks = [], [], []
    for i in range(spec.nobstacle):  # one masked kNN per point: the samples that delivered it
        cols = slice(2 * (nt + i), 2 * (nt + i) + 2)
        seen = memory.valid & jnp.all(jnp.isfinite(memory.y[:, cols]), axis=1)
        nb = knn(memory.replace(valid=seen), q, k, radius)
        rows = jnp.maximum(nb.idx, 0)
        keys = jax.random.split(jax.random.fold_in(key, i), q.shape[0])
        p, s, ok = jax.vmap(lambda kk, dq, yy, m, oq: predict_points(kk, dq, yy, m, oq, i, estimator, kappa, gamma))(
            keys, memory.q[rows] - q[:, None, :], memory.y[rows][:, :, 2 * nt:], nb.mask, o_query)
        preds.append(p)
        sigs.append(s)
        oks.append(ok & (s <= max_sigma))
    o_pred, o_sig, ok = jnp.stack(preds, 1), jnp.stack(sigs, 1), jnp.stack(oks, 1)
    return jax.vmap(lambda yy, p, s, o: fill(spec, yy, p, s, o))(y, o_pred, o_sig, ok)


HIDDEN_PX = 20.0  # an undelivered point predicted deeper inside the image than this is hidden (inside the outline)


def inherit(spec, y, J, y_src, J_src):
    """A planner node's obstacle points the camera did not deliver, taken from a prediction (issue 20).

    Where ``y`` has no reading of an obstacle point and the prediction ``y_src`` (the node's own
    fit, or its parent's local model carried to the node) places it beyond the image border or
    within ``HIDDEN_PX`` of it, the node keeps the prediction and its Jacobian rows from ``J_src``,
    so that edges from the node predict where the point goes. Deeper inside the image an
    undelivered point is hidden by the obstacle itself (inside its outline) and stays NaN.
    Target points are never touched. Shapes: y, y_src (ny,); J, J_src (ny, nq); batch with vmap.

    Returns:
      y (ny,), J (ny, nq)
    """
    npts, nt = spec.npts, spec.ntarget
    obst = jnp.arange(npts) >= nt
    p = y_src.reshape(npts, 2)
    take = obst & ~delivered(y.reshape(npts, 2)) & delivered(p)
    take = take & (border_distance(jnp.where(delivered(p)[:, None], p, 0.0), spec.image_size) < HIDDEN_PX)
    rows = jnp.repeat(take, 2)
    return jnp.where(rows, y_src, y), jnp.where(rows[:, None], J_src, J)


def predict_obstacle(spec, memory: Memory, q, y, *, key=None, k: int = K, radius: float = RADIUS,
                     kappa: float = KAPPA, gamma: float = GAMMA, max_sigma: float = MAX_SIGMA_PX,
                     estimator: str = "tukey"):
    """Readings with their undelivered obstacle points predicted from the memory, and the predictions' sigma.

    Args:
      spec:      the scene spec (static)
      memory:    raw samples (NaN where not delivered)
      q:         query joint angles, rad                                  (B, nq)
      y:         the queries' own readings, NaN = not delivered           (B, ny)
      key:       PRNG key of the robust fits (None: ``jax.random.key(0)``)
      k, radius: neighbours per point's fit and their largest distance, rad
      kappa:     sigma in units of the fit's residual scale
      gamma:     sigma per px of the point's travel from its data
      max_sigma: no prediction where sigma is larger, px
      estimator: "ls", "huber" or "tukey"

    Returns:
      y (B, ny) with predicted obstacle points filled in, o_sigma (B, nob): 0 for delivered
      points, sigma for predicted ones, NaN for points neither delivered nor predicted. Pass
      both to ``validity.check_points(..., o_sigma=o_sigma)``.
    """
    q = jnp.asarray(q, memory.q.dtype)
    y = jnp.asarray(y, memory.y.dtype)
    if q.ndim != 2 or q.shape[1] != spec.nq or y.shape != (q.shape[0], spec.ny):
        raise ValueError(f"predict_obstacle expects q (B, {spec.nq}) and y (B, {spec.ny}), got {q.shape} and {y.shape}")
    key = jax.random.key(0) if key is None else key
    return _predict_jit(spec, memory, q, y, key, jnp.float32(radius), jnp.float32(kappa), jnp.float32(gamma), jnp.float32(max_sigma),
                        int(k), estimator)


__all__ = ["KAPPA", "GAMMA", "MAX_SIGMA_PX", "HIDDEN_PX", "inherit", "predict_points", "fill", "predict_obstacle"]
