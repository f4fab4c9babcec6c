"""The servo's point tracks: a Kalman filter per target point and the camera's noise, measured online.

Model-free: the filter's motion model is the servo's own Broyden estimate Ĵ (a point moves by
``Ĵ_i Δq`` when the joints move by ``Δq``), and the noise level comes from the readings themselves.

* **Noise** (``noise_scale``): for a point trusted at three consecutive steps, the second
  difference of its readings corrected by Ĵ,
  ``d = y_t − 2 y_{t−1} + y_{t−2} − Ĵ_i (q_t − 2 q_{t−1} + q_{t−2})``,
  has variance ``6 σ²`` per coordinate (white noise ``σ``), while the model's error enters only
  through the change of the joint step (nearly none in steady motion or at rest) and the
  curvature over two steps. The estimate is the MAD scale of the last ``W`` steps' ``|d|``:
  ``σ̂ = median |d| / (Φ⁻¹(3/4) √6)``. Readings the gate rejected never enter it, so outliers do not.
* **Filter** (``predict``, ``correct``): per point an isotropic Kalman filter on the image position.
  Between updates the estimate moves with ``Ĵ_i (q − q_a)`` and its variance grows by the model's
  error, ``(κ ‖Ĵ_i (q − q_a)‖)²``; a trusted reading with noise ``σ̂²`` corrects it with gain
  ``K = P⁻ / (P⁻ + σ̂²)``. With ``σ̂ = 0`` (not measured yet) the filter returns the reading itself.
  The variance never falls below ``σ̂² / memory``: a track averages at most about ``memory`` readings,
  so a bias of the prediction (Ĵ's error during the approach) decays within as many steps instead of
  being averaged in by a filter that has grown overconfident.

Shapes: ``nt`` target points, ``W`` window steps, ``nq`` joints.

References:
  R. E. Kalman, J. Basic Eng. 1960; F. R. Hampel, JASA 1974 (the MAD scale);
  M. Jägersand, O. Fuentes, R. Nelson, ICRA 1997 (Broyden-estimated image motion).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MAD_NORMAL = 0.6744897501960817  # Φ⁻¹(3/4): median |x| of a standard normal
SECOND_DIFF_VAR = 6.0  # variance of y_t − 2 y_{t−1} + y_{t−2} in units of σ²


def second_difference(y, y1, y2, Jp, q, q1, q2):
    """Ĵ-corrected second difference of each point's readings over three steps.

    Args:
      y, y1, y2: readings of each point at t, t−1, t−2, px                  (nt, 2)
      Jp:        Ĵ per point, px/rad                                           (nt, 2, nq)
      q, q1, q2: joint angles at t, t−1, t−2, rad                              (nq,)

    Returns:
      ``y − 2 y1 + y2 − Ĵ (q − 2 q1 + q2)``, px                               (nt, 2)
    """
    return y - 2.0 * y1 + y2 - jnp.einsum("pcj,j->pc", Jp, q - 2.0 * q1 + q2)


def noise_scale(window, min_samples: int):
    """The MAD estimate ``σ̂`` (px) of the white pixel noise from a window of second differences.

    Args:
      window:      |second differences|, NaN where none was taken          (W, nt, 2)
      min_samples: fewer finite entries than this: 0 (not measured yet)

    Returns:
      σ̂, px                                                                      ()
    """
    a = jnp.abs(window.reshape(-1).astype(jnp.float32))
    n = jnp.sum(jnp.isfinite(a))
    med = nan_median_nonneg(a)
    return jnp.where(n >= min_samples, med / (MAD_NORMAL * jnp.sqrt(SECOND_DIFF_VAR)), 0.0).astype(window.dtype)


def nan_median_nonneg(a):
    """``jnp.nanmedian`` of non-negative float32 values ``a`` (N,) (NaN: absent; 0 when all are), without a sort.

    A non-negative float's bits, read as an int32, order as the floats do, so the k-th smallest value is
    found bit by bit from the top: 31 counting passes over ``a``, elementwise and vectorised (a sort of a
    few hundred values per rollout and step was three quarters of the servo's time on XLA's CPU). For an
    even count the two middle values are averaged as ``nanmedian`` does."""
    finite = jnp.isfinite(a)
    n = jnp.sum(finite)
    bits = jnp.where(finite, jax.lax.bitcast_convert_type(a, jnp.int32), jnp.int32(0x7F800000))  # NaN above all

    def kth(k):  # the bits of the k-th smallest (0-based) of the finite values
        def bit(i, prefix):
            cand = prefix | (jnp.int32(1) << (30 - i))
            return jnp.where(jnp.sum(bits < cand) <= k, cand, prefix)

        return jax.lax.fori_loop(0, 31, bit, jnp.int32(0))

    lo_bits = kth(jnp.maximum((n - 1) // 2, 0))
    lo = jax.lax.bitcast_convert_type(lo_bits, jnp.float32)
    # the upper middle value: lo again where enough values equal it, else the smallest value above it
    above = jnp.min(jnp.where(bits > lo_bits, bits, jnp.int32(0x7F800000)))
    hi_bits = jnp.where(jnp.sum(bits <= lo_bits) > n // 2, lo_bits, above)
    hi = jax.lax.bitcast_convert_type(hi_bits, jnp.float32)
    return jnp.where(n > 0, lo * 0.5 + hi * 0.5, 0.0)


def predict(x, P, q_a, Jp, q, model_error: float):
    """Prediction of each point's track at ``q`` from its last update at ``q_a``.

    Args:
      x:           filtered positions at the last update, px                     (nt, 2)
      P:           their variance per coordinate, px²                             (nt,)
      q_a:         joint angles of the last update, rad                           (nt, nq)
      Jp:          Ĵ per point, px/rad                                            (nt, 2, nq)
      q:           joint angles now, rad                                          (nq,)
      model_error: κ, relative error of the predicted motion

    Returns:
      (predicted positions (nt, 2), predicted variance (nt,))
    """
    move = jnp.einsum("pcj,pj->pc", Jp, q[None, :] - q_a)
    return x + move, P + (model_error**2) * jnp.sum(move**2, axis=-1)


def correct(x_pred, P_pred, y, trusted, noise_var, memory: float):
    """Kalman correction of the trusted points by their readings; the others keep the prediction.

    Args:
      x_pred:    predicted positions, px                                       (nt, 2)
      P_pred:    predicted variance per coordinate, px²                         (nt,)
      y:         readings (any value where not trusted), px                    (nt, 2)
      trusted:   point passed the gate                                          (nt,)
      noise_var: σ̂², px²                                                          ()
      memory:    the variance floor is ``σ̂² / memory``

    Returns:
      (positions (nt, 2), variance (nt,)); a point with ``P_pred + σ̂² = 0`` takes its reading.
    """
    S = P_pred + noise_var
    K = jnp.where(S > 0, P_pred / jnp.where(S > 0, S, 1.0), 1.0)
    x = jnp.where(trusted[:, None], x_pred + K[:, None] * (jnp.where(trusted[:, None], y, x_pred) - x_pred), x_pred)
    P = jnp.where(trusted, jnp.maximum((1.0 - K) * P_pred, noise_var / memory), P_pred)
    return x, P


__all__ = ["MAD_NORMAL", "SECOND_DIFF_VAR", "correct", "nan_median_nonneg", "noise_scale", "predict", "second_difference"]
