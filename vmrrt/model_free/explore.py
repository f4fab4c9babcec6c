"""Orthogonal exploratory motions: measure ``q ± δ eᵢ`` through an observer.

Used where a region of joint space holds too few samples: the ``2 nq + 1`` readings
(centre and both motions along each joint) become memory samples, and their central
differences give a first Jacobian estimate. The observer is a plain function
``(key, q (B, nq)) -> y (B, ny)``; nothing here sees a model.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from vmrrt.types import Observer



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Exploration:
    """Result of exploring around ``B`` centres.

    Attributes:
      q:        the measured configurations, centre first, then +e₀, −e₀, +e₁ …  (B * (2 nq + 1), nq)
      y:        their readings as delivered, NaN kept                          (B * (2 nq + 1), ny)
      J:        difference estimate of ∂y/∂q, 0 where not available            (B, ny, nq)
      J_ok:     the entry came from two finite readings                        (B, ny, nq)
      point_ok: every column of the point's rows is available                  (B, npts)
    """

    q: jax.Array
    y: jax.Array
    J: jax.Array
    J_ok: jax.Array
    point_ok: jax.Array


def motions(q: jax.Array, delta: float, limits: tuple | None = None) -> jax.Array:
    """The centre and ``q ± δ eᵢ`` per centre, clipped into ``limits`` when given.

    A numpy ``q`` gives a numpy result of its dtype (the planner's host loop), a JAX one a JAX array.

    Args:
      q:      centres, rad                                  (B, nq)
      delta:  motion along each joint, rad
      limits: optional (q_low (nq,), q_high (nq,)) joint limits, rad

    Returns:
      configurations, centre then +e₀, −e₀, +e₁, −e₁ …       (B, 2 nq + 1, nq)
    """
    xp = np if isinstance(q, np.ndarray) else jnp
    nq = q.shape[-1]
    eye = xp.eye(nq, dtype=q.dtype)
    steps = xp.concatenate([xp.zeros((1, nq), q.dtype), xp.stack([eye, -eye], 1).reshape(2 * nq, nq)])
    out = q[:, None, :] + q.dtype.type(delta) * steps[None]
    if limits is not None:
        lo, hi = (xp.asarray(a, q.dtype) for a in limits)
        out = xp.clip(out, lo, hi)
    return out


def explore(key: jax.Array, observer: Observer, q: jax.Array, delta: float = 0.01, limits: tuple | None = None) -> Exploration:
    """Measures orthogonal exploratory motions around each centre; one observer call.

    The Jacobian column ``i`` is the central difference ``(y₊ − y₋) / (q₊ − q₋)ᵢ``; where a
    point is missing (NaN) in one of the two, the one-sided difference with the centre is used;
    where neither is available the entry is 0 and ``J_ok`` is False. Differences are not robust
    to outlier readings: label the new samples with ``estimate_jacobians`` once in memory.

    Args:
      key:      PRNG key, passed to the observer
      observer: ``(key, q (N, nq)) -> y (N, ny)``, e.g. ``World.observer()``
      q:        centres, rad                                           (B, nq) or (nq,)
      delta:    motion along each joint, rad (> 0)
      limits:   optional (q_low, q_high) joint limits to stay within, rad

    Returns:
      ``Exploration``.

    References:
      M. Jägersand, O. Fuentes, R. Nelson, ICRA 1997 (exploratory motions for UVS).
    """
    q = jnp.asarray(q)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[0] < 1:
        raise ValueError(f"explore expects centres q of shape (B, nq) or (nq,), got {q.shape}")
    if not delta > 0:
        raise ValueError(f"explore needs a motion delta > 0, got {delta}")
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(jnp.float32)
    B, nq = q.shape
    Q = motions(q, delta, limits)  # (B, 2nq+1, nq)
    flat = Q.reshape(B * (2 * nq + 1), nq)
    y = jnp.asarray(observer(key, flat))
    if y.ndim != 2 or y.shape[0] != flat.shape[0] or y.shape[1] % 2:
        raise ValueError(f"observer returned shape {y.shape}; expected ({flat.shape[0]}, ny) with even ny")
    ny = y.shape[1]
    Y = y.reshape(B, 2 * nq + 1, ny)
    Yc, Yp, Ym = Y[:, 0], Y[:, 1::2], Y[:, 2::2]  # (B, ny), (B, nq, ny), (B, nq, ny)
    Qc, Qp, Qm = Q[:, 0], Q[:, 1::2], Q[:, 2::2]  # (B, nq), (B, nq, nq)
    idx = jnp.arange(nq)
    hp = (Qp[:, idx, idx] - Qc)[..., None]  # (B, nq, 1) actual steps (limits may shorten them)
    hm = (Qc - Qm[:, idx, idx])[..., None]

    def pairs_finite(a):  # a point counts only when both its coordinates are delivered
        f = jnp.isfinite(a).reshape(a.shape[:-1] + (ny // 2, 2)).all(-1)
        return jnp.repeat(f, 2, axis=-1)

    fp, fm, fc = pairs_finite(Yp), pairs_finite(Ym), pairs_finite(Yc)[:, None, :]
    tiny = 1e-12

    def diff(a, b, h, ok):
        ok = ok & (h > tiny)
        return jnp.where(ok, (jnp.where(ok, a, 0.0) - jnp.where(ok, b, 0.0)) / jnp.where(ok, h, 1.0), 0.0), ok

    central, ok_c = diff(Yp, Ym, hp + hm, fp & fm)
    fwd, ok_f = diff(Yp, Yc[:, None], hp, fp & fc)
    bwd, ok_b = diff(Yc[:, None], Ym, hm, fm & fc)
    Jt = jnp.where(ok_c, central, jnp.where(ok_f, fwd, bwd))  # (B, nq, ny)
    okt = ok_c | ok_f | ok_b
    J, J_ok = jnp.swapaxes(Jt, 1, 2), jnp.swapaxes(okt, 1, 2)
    point_ok = J_ok.reshape(B, ny // 2, 2 * nq).all(-1)
    return Exploration(q=flat, y=y, J=J, J_ok=J_ok, point_ok=point_ok)


__all__ = ["Exploration", "explore", "motions"]
