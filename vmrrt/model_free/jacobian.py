"""Visual-motor Jacobian estimators: LS / Huber / Tukey IRLS over one neighbourhood, Broyden.

The local model of one neighbourhood around a query ``q0`` is affine,
``y ≈ y0 + J (q − q0)``, fitted point by point: the two rows (u, v) of an image
point share one robust weight per neighbour, and a residual is the pixel distance
between a neighbour's reading of the point and the model's.

Kernels take one neighbourhood and are batched with ``jax.vmap``; none is jitted.

Shapes: ``K`` neighbours, ``m = nq + 1`` parameters per coordinate (intercept and
one slope per joint), ``S`` random minimal subsets.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free.linalg import cholesky_solve

ESTIMATORS = ("ls", "huber", "tukey")
HUBER_C = 2.0  # pixel-distance residual in units of the scale; ~95% efficiency for 2-D Gaussian
TUKEY_C = 4.685  # Tukey biweight cut-off in units of the scale
RAYLEIGH_MEDIAN = 1.1774100225154747  # median of |r|/sigma for a 2-D Gaussian residual (sqrt(2 ln 2))
N_SCORE = 16  # neighbours whose median residual scores a minimal subset (the nearest valid ones)
# Floor of the robust residual scale, pixels. Image measurements are not more precise than about
# half a pixel (tracking, quantisation), and with few neighbours per parameter (n - m small) or
# nearly noise-free data the MAD collapses towards 0 (the fit interpolates), which would make the
# curvature of the true map and sub-pixel noise look like outliers. With the floor a reading is
# flagged only when it lies more than threshold * 0.5 px (2.5 px at the default 5) off the fit.
MIN_SCALE_PX = 0.5
MIN_SUBSET_PIVOT = 1e-4  # smallest relative Cholesky pivot of a minimal subset's design (else degenerate)


# ----------------------------------------------------------------------------------- Broyden


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BroydenState:
    """State of a Broyden-updated Jacobian.

    Attributes:
      J:         current estimate                                   (ny, nq)
      count:     number of updates that changed at least one row     ()
      accepted:  rows changed by the last update                     (ny,)
    """

    J: jax.Array
    count: jax.Array
    accepted: jax.Array

    def replace(self, **kw) -> "BroydenState":
        return dataclasses.replace(self, **kw)


class Broyden(NamedTuple):
    """An Optax-style ``(init, update)`` pair for a rank-one secant-updated Jacobian."""

    init: Callable[[jax.Array], BroydenState]
    update: Callable[[BroydenState, jax.Array, jax.Array], BroydenState]


def broyden(alpha: float = 1.0, min_step: float = 1e-6, max_innovation: float = float("inf")) -> Broyden:
    """Broyden's rank-one update ``J ← J + α (Δy − J Δq) Δqᵀ / (Δqᵀ Δq)`` with guards.

    Guards, applied per image point (its two rows together):
      * ``‖Δq‖ < min_step``: nothing is updated (the secant is noise).
      * a NaN in a point's ``Δy`` (reading not delivered): that point's rows keep their value.
      * an outlier innovation, ``‖(Δy − J Δq)_point‖ > max_innovation`` pixels: that point's
        rows keep their value. ``inf`` (default) disables the guard.
    With ``α = 1`` and no guard triggered, the updated ``J`` satisfies ``J Δq = Δy`` exactly
    (up to rounding).

    Args:
      alpha:          step of the update, in (0, 1]
      min_step:       smallest joint motion ‖Δq‖ (rad) that updates the estimate
      max_innovation: largest per-point innovation (pixels) accepted as an inlier

    Returns:
      ``Broyden(init, update)``: ``init(J0 (ny, nq)) -> state`` and
      ``update(state, dq (nq,), dy (ny,)) -> state``; both are pure and jittable,
      batch them with ``jax.vmap``.

    References:
      C. G. Broyden, Math. Comp. 1965; M. Jägersand, O. Fuentes, R. Nelson, ICRA 1997.
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"broyden alpha must lie in (0, 1], got {alpha}")
    if min_step < 0.0:
        raise ValueError(f"broyden min_step must be >= 0, got {min_step}")
    if not max_innovation > 0.0:
        raise ValueError(f"broyden max_innovation must be > 0, got {max_innovation}")

    def init(J0: jax.Array) -> BroydenState:
        J0 = jnp.asarray(J0)
        if J0.ndim != 2 or J0.shape[0] % 2:
            raise ValueError(f"broyden init expects J0 of shape (ny, nq) with even ny, got {J0.shape}")
        return BroydenState(J0, jnp.zeros((), jnp.int32), jnp.zeros(J0.shape[0], bool))

    def update(state: BroydenState, dq: jax.Array, dy: jax.Array) -> BroydenState:
        J = state.J
        ny, nq = J.shape
        if dq.shape != (nq,) or dy.shape != (ny,):
            raise ValueError(f"broyden update expects dq ({nq},) and dy ({ny},), got {dq.shape} and {dy.shape}")
        dq = dq.astype(J.dtype)
        step2 = jnp.dot(dq, dq)
        moved = step2 >= min_step**2
        innovation = dy - J @ dq  # (ny,)
        pair_ok = jnp.all(jnp.isfinite(innovation).reshape(-1, 2), axis=1)
        pair_norm = jnp.linalg.norm(jnp.where(jnp.isfinite(innovation), innovation, 0.0).reshape(-1, 2), axis=1)
        pair_ok = pair_ok & (pair_norm <= max_innovation) & moved
        rows = jnp.repeat(pair_ok, 2)
        innovation = jnp.where(rows, innovation, 0.0)
        J_new = J + alpha * jnp.outer(innovation, dq) / jnp.where(moved, step2, 1.0)
        return BroydenState(J_new, state.count + jnp.any(rows).astype(jnp.int32), rows)

    return Broyden(init, update)


# ------------------------------------------------------------------------- robust regression


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Fit:
    """A local affine fit ``y ≈ y0 + J (q − q0)`` of one neighbourhood; all fields finite.

    Attributes:
      J:         Jacobian estimate, zero rows where not ``point_ok``     (ny, nq)
      y0:        fitted reading at the query ``q0``                      (ny,)
      weights:   robust weight of each neighbour for each point, in [0,1] (K, npts)
      u:         standardised residual ‖r‖/scale (large where invalid)   (K, npts)
      scale:     robust residual scale per point, pixels                 (npts,)
      cond:      condition number of the neighbourhood's joint motions   ()
      point_ok:  the point has >= nq + 1 neighbours with a valid reading (npts,)
      n_valid:   neighbours with a valid reading of the point            (npts,)
    """

    J: jax.Array
    y0: jax.Array
    weights: jax.Array
    u: jax.Array
    scale: jax.Array
    cond: jax.Array
    point_ok: jax.Array
    n_valid: jax.Array


def fit(
    key: jax.Array | None,
    dq: jax.Array,
    y: jax.Array,
    valid: jax.Array,
    *,
    estimator: str = "tukey",
    n_subsets: int = 16,
    n_iter: int = 8,
    n_rescale: int = 3,
    n_score: int = N_SCORE,
    min_scale: float = MIN_SCALE_PX,
    shared_subsets: bool = False,
) -> Fit:
    """Fits ``y ≈ y0 + J dq`` to one neighbourhood by LS, or Huber / Tukey IRLS.

    Huber and Tukey start from the best of ``n_subsets`` random minimal subsets (``nq + 1``
    neighbours with a valid reading, drawn per point) by median residual (LMedS) over the
    point's first ``n_score`` valid neighbours (the nearest, in the batched entry point), then run
    ``n_iter`` IRLS steps; the first ``n_rescale`` take a fresh MAD scale of the residual norms,
    the later ones keep it (an M-step with fixed scale is cheaper and converges). LS weighs every
    valid reading equally. Invalid readings (NaN, or ``valid`` False) never enter a fit.

    Where every point with ``nq + 1`` valid readings has them at every real neighbour (no NaN
    among the real neighbours' readings of a fitted point), the points' minimal subsets and
    scored neighbours coincide; ``shared_subsets=True`` then draws them, and factors their
    normal equations, once for all points. It gives the same fit, faster; it is the caller's
    promise (``vmrrt.model_free.estimate`` checks it per chunk of queries): where it does not hold, the
    points with NaN-bearing neighbours get subsets that may hold invalid readings.

    Args:
      key:       PRNG key for the minimal subsets (unused, may be None, for "ls")
      dq:        neighbours' joint offsets ``q_k − q0``, rad               (K, nq)
      y:         neighbours' readings, NaN where not delivered, pixels    (K, ny)
      valid:     the neighbour is real (found, within radius)             (K,)
      estimator: "ls", "huber" or "tukey"
      n_subsets: random minimal subsets tried for the high-breakdown start
      n_iter:    IRLS iterations
      n_rescale: IRLS iterations that re-estimate the scale
      n_score:   valid neighbours (the first ones) whose median residual scores a subset
      min_scale: floor of the residual scale, pixels (``MIN_SCALE_PX``: see there)
      shared_subsets: one set of minimal subsets for all points (static; see above)

    Returns:
      ``Fit``; batch over neighbourhoods with ``jax.vmap``.

    References:
      A. Shademan, A.-M. Farahmand, M. Jägersand, ICRA 2010; P. J. Rousseeuw, JASA 1984 (LMedS).
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; expected one of {ESTIMATORS}")
    K, nq = dq.shape
    if y.ndim != 2 or y.shape[0] != K or y.shape[1] % 2 or valid.shape != (K,):
        raise ValueError(f"fit expects dq (K, nq), y (K, ny) with even ny, valid (K,); got {dq.shape}, {y.shape}, {valid.shape}")
    if estimator != "ls" and key is None:
        raise ValueError(f"estimator {estimator!r} needs a PRNG key for its minimal subsets")
    ny = y.shape[1]
    npts, m = ny // 2, nq + 1
    dtype = jnp.result_type(dq.dtype, y.dtype, jnp.float32)
    dq, y = dq.astype(dtype), y.astype(dtype)

    yp = y.reshape(K, npts, 2)
    pvalid = valid[:, None] & jnp.all(jnp.isfinite(yp), axis=-1) & jnp.all(jnp.isfinite(dq), axis=-1)[:, None]
    yp = jnp.where(pvalid[..., None], yp, 0.0)
    nbr = valid & jnp.all(jnp.isfinite(dq), axis=-1)
    dq = jnp.where(nbr[:, None], dq, 0.0)
    n_valid = pvalid.sum(0)  # (npts,)
    point_ok = n_valid >= m

    # Scale the joint offsets to unit RMS so that the normal equations are well scaled.
    s = jnp.sqrt(jnp.sum(dq**2) / jnp.maximum(nbr.sum() * nq, 1)) + jnp.asarray(1e-12, dtype)
    X = jnp.concatenate([jnp.ones((K, 1), dtype), dq / s], axis=1)  # (K, m)
    w_valid = pvalid.T.astype(dtype)  # (npts, K)

    ypt = jnp.swapaxes(yp, 0, 1)  # (npts, K, 2)

    def residuals(theta):  # theta (npts, m, 2) -> pixel distances (npts, K)
        return _residuals(X, ypt, theta)

    def mad_scale(r, mask):
        n = mask.sum(-1)
        med = _masked_median(r, mask)
        corr = 1.0 + 5.0 / jnp.maximum(n - m, 1)
        return jnp.maximum(jnp.where(n > 0, med, 0.0) * corr / RAYLEIGH_MEDIAN, min_scale)

    theta = _wls(X, yp, w_valid)
    if estimator != "ls":
        pattern = nbr[:, None] if shared_subsets else pvalid
        theta = _lmeds_start(key, X, yp, pattern, n_subsets, n_score, theta)
        weight_fn = _huber if estimator == "huber" else _tukey
        mask = pvalid.T

        def rescaled(_, carry):  # IRLS step with a fresh MAD scale
            theta, _ = carry
            r = residuals(theta)
            scale = mad_scale(r, mask)
            return reweighted(theta, r, scale), scale

        def fixed(_, carry):  # IRLS step keeping the scale
            theta, scale = carry
            return reweighted(theta, residuals(theta), scale), scale

        def reweighted(theta, r, scale):
            w = weight_fn(r / scale[:, None]) * w_valid
            enough = jnp.sum(w > 1e-6, axis=-1) >= m
            return jnp.where(enough[:, None, None], _wls(X, yp, w), theta)

        carry = jax.lax.fori_loop(0, min(n_rescale, n_iter), rescaled, (theta, jnp.ones(npts, dtype)))
        theta, _ = jax.lax.fori_loop(0, max(n_iter - n_rescale, 0), fixed, carry)

    r = residuals(theta)
    scale = mad_scale(r, pvalid.T)
    u = jnp.where(pvalid.T, r / scale[:, None], jnp.inf).T  # (K, npts)
    if estimator == "ls":
        weights = pvalid.astype(dtype)
    else:
        weights = jnp.where(pvalid, (_huber if estimator == "huber" else _tukey)(jnp.where(pvalid, u, 0.0)), 0.0)
    u = jnp.minimum(u, 1e30)

    theta = jnp.where(point_ok[:, None, None], theta, 0.0)
    y0 = theta[:, 0, :].reshape(ny)
    J = (jnp.swapaxes(theta[:, 1:, :], 1, 2) / s).reshape(ny, nq)

    xc = (X[:, 1:] - jnp.sum(X[:, 1:] * nbr[:, None], 0) / jnp.maximum(nbr.sum(), 1)) * nbr[:, None]
    ev = jnp.linalg.eigvalsh(xc.T @ xc)
    cond = jnp.sqrt(ev[-1] / jnp.maximum(ev[0], 1e-12 * ev[-1] + 1e-30))
    cond = jnp.where(nbr.sum() > nq, jnp.minimum(cond, 1e8), 1e8)
    return Fit(J, y0, weights, u, scale, cond, point_ok, n_valid)


def fit_ls(dq: jax.Array, y: jax.Array, valid: jax.Array, **kw) -> Fit:
    """Least-squares fit of one neighbourhood (the baseline); see ``fit``."""
    return fit(None, dq, y, valid, estimator="ls", **kw)


def fit_huber(key: jax.Array, dq: jax.Array, y: jax.Array, valid: jax.Array, **kw) -> Fit:
    """Huber M-estimate of one neighbourhood by IRLS from an LMedS start; see ``fit``."""
    return fit(key, dq, y, valid, estimator="huber", **kw)


def fit_tukey(key: jax.Array, dq: jax.Array, y: jax.Array, valid: jax.Array, **kw) -> Fit:
    """Tukey biweight M-estimate of one neighbourhood by IRLS from an LMedS start; see ``fit``."""
    return fit(key, dq, y, valid, estimator="tukey", **kw)


# ----------------------------------------------------------------------------------- helpers


def _huber(u):
    return jnp.where(u <= HUBER_C, 1.0, HUBER_C / jnp.maximum(u, HUBER_C))


def _tukey(u):
    return jnp.where(u < TUKEY_C, (1.0 - (u / TUKEY_C) ** 2) ** 2, 0.0)


def _masked_median(x: jax.Array, mask: jax.Array, squared: bool = False) -> jax.Array:
    """Median of ``x`` over its last axis where ``mask``; +inf where the mask is empty.

    With ``squared``, ``x`` holds squares and the result is the median of their square roots
    (the ranks of squares are those of their roots, so only the two middle values are rooted).
    Sort-free, by counting comparisons: with ``rank_i = #{j : x_j < x_i}``, the p-th smallest
    value (0-based) is ``max{x_i : rank_i <= p}``, ties included. For the 16-64 values of a
    neighbourhood these ``K²`` compares are one fused elementwise pass, several times faster
    than ``lax.top_k`` or ``sort`` over many short rows on XLA's CPU backend.
    """
    K = x.shape[-1]
    n = mask.sum(-1)
    x = jnp.where(mask, x, jnp.inf)
    rank = sum((x[..., j, None] < x).astype(jnp.int32) for j in range(K))  # (..., K)
    lo = jnp.maximum((n - 1) // 2, 0)[..., None]
    hi = (n // 2)[..., None]
    a = jnp.max(jnp.where(rank <= lo, x, -jnp.inf), axis=-1)
    b = jnp.max(jnp.where(rank <= hi, x, -jnp.inf), axis=-1)
    if squared:
        a, b = jnp.sqrt(a), jnp.sqrt(b)
    return jnp.where(n > 0, 0.5 * (a + b), jnp.inf)


def _residuals(X: jax.Array, ypt: jax.Array, theta: jax.Array, squared: bool = False) -> jax.Array:
    """Pixel distances ``‖y − [1, dq] θ‖`` (their squares with ``squared``): X (K, m) or per point
    (npts, K, m), ypt (npts, K, 2), θ (..., npts, m, 2) -> (..., npts, K).

    Written as sums over the m columns, u and v apart (not ``einsum``): one fused
    elementwise pass; XLA's CPU backend is 3-4x slower on the equivalent batched contraction
    followed by the transposes it needs.
    """
    m = X.shape[-1]
    tc = jnp.moveaxis(theta, (-2, -1), (0, 1))  # θ component-major, (m, 2, ..., npts)
    du = sum(X[..., i] * tc[i, 0, ..., None] for i in range(m)) - ypt[..., 0]
    dv = sum(X[..., i] * tc[i, 1, ..., None] for i in range(m)) - ypt[..., 1]
    d2 = du * du + dv * dv
    return d2 if squared else jnp.sqrt(d2)


def _ridge(G: list) -> list:
    """Adds ``1e-6 · tr(G)/m + 1e-9`` to the diagonal: finite solutions for rank-deficient designs."""
    m = len(G)
    lam = 1e-6 * sum(G[i][i] for i in range(m)) / m + 1e-9
    return [[G[i][j] + lam if i == j else G[i][j] for j in range(m)] for i in range(m)]


def _wls(X: jax.Array, yp: jax.Array, w: jax.Array) -> jax.Array:
    """Per-point weighted LS: X (K, m), yp (K, npts, 2), w (npts, K) -> theta (npts, m, 2).

    The normal equations of all points come from two small matrix products per
    neighbourhood (``Σ_k w_pk x_ki x_kj`` and ``Σ_k w_pk x_ki y_pkc``), batched GEMMs under
    ``vmap``; the ``m × m`` systems are then solved by the unrolled Cholesky.
    """
    m = X.shape[1]
    ii, jj = np.tril_indices(m)
    pos = {(int(i), int(j)): t for t, (i, j) in enumerate(zip(ii, jj))}
    Gf = w @ (X[:, ii] * X[:, jj])  # (npts, m(m+1)/2)
    bf = jnp.einsum("pkc,ki->pic", w[..., None] * jnp.swapaxes(yp, 0, 1), X)  # (npts, m, 2)
    G = [[Gf[:, pos[i, j]] if j <= i else None for j in range(m)] for i in range(m)]
    return cholesky_solve(_ridge(G), [bf[:, i] for i in range(m)])


def _valid_order(pvalid: jax.Array):
    """Per point, the neighbours with a valid reading first, in their order: (npts, K) indices and counts (npts,).

    The p-th valid neighbour (p < n) is the number of neighbours with at most p valid ones
    up to and including them: a stable partition by counting, without a sort. Entries past
    ``n`` are arbitrary (but in range).
    """
    K = pvalid.shape[0]
    c = jnp.cumsum(pvalid.T.astype(jnp.int32), axis=-1)  # (npts, K)
    perm = sum((c[:, k, None] <= jnp.arange(K)).astype(jnp.int32) for k in range(K))
    return jnp.minimum(perm, K - 1), pvalid.sum(0)


def subset_indices(key: jax.Array, pvalid: jax.Array, n_subsets: int, m: int) -> jax.Array:
    """Random minimal subsets, per point, of ``m`` distinct neighbours with a valid reading.

    Args:
      key:       PRNG key
      pvalid:    the neighbour's reading of the point is valid               (K, npts)
      n_subsets: subsets S
      m:         subset size (nq + 1)

    Returns:
      neighbour indices; arbitrary where a point has fewer than m valid        (S, npts, m)
    """
    return _draw_subsets(key, *_valid_order(pvalid), n_subsets, m)


def _draw_subsets(key: jax.Array, perm: jax.Array, n: jax.Array, n_subsets: int, m: int) -> jax.Array:
    """``subset_indices`` from ``_valid_order``: perm (npts, K), n (npts,) -> (S, npts, m)."""
    npts, K = perm.shape
    uni = jax.random.uniform(key, (n_subsets, m))
    chosen, srt = [], []  # draw order, and the same positions ascending
    for j in range(m):  # uniform without replacement: the r-th of the not yet chosen
        r = jnp.floor(uni[:, j, None] * jnp.maximum(n - j, 1)).astype(jnp.int32)
        r = jnp.minimum(r, jnp.maximum(n - j - 1, 0))
        for s in srt:
            r = r + (r >= s)
        lo = [jnp.full_like(r, -1)] + srt
        hi = srt + [jnp.full_like(r, K)]
        srt = [jnp.minimum(hi[i], jnp.maximum(lo[i], r)) for i in range(j + 1)]  # insert r
        chosen.append(r)
    pos = jnp.minimum(jnp.stack(chosen, -1), K - 1)  # (S, npts, m)
    return jnp.take_along_axis(jnp.broadcast_to(perm, (n_subsets, npts, K)), pos, axis=-1)


def _lmeds_start(key, X, yp, pattern, n_subsets, n_score, fallback):
    """Best of ``n_subsets`` exact fits to random minimal subsets, per point, by median residual
    (``fallback`` (npts, m, 2) where every subset of a point is degenerate).

    ``pattern`` (K, npts) is where the readings are valid; or (K, 1), one column for all
    points (``fit``'s ``shared_subsets``): then the subsets, their normal equations and
    Cholesky factors, and the scored neighbours are computed once and broadcast over the points.
    The median is taken over the first ``n_score`` neighbours with a valid reading of the
    point (the nearest, when neighbours come nearest first), or all of them if fewer.
    """
    K, m = X.shape
    npts = yp.shape[1]
    ypt = jnp.swapaxes(yp, 0, 1)  # (npts, K, 2)
    pts = jnp.arange(npts)
    perm, n = _valid_order(pattern)  # (npts or 1, K), (npts or 1,)
    idx = _draw_subsets(key, perm, n, n_subsets, m)  # (S, npts or 1, m)
    Xg = X[idx]  # (S, npts, member, column): whole rows, one gather
    Yg = ypt[pts[None, :, None], idx]  # (S, npts, member, 2), whatever idx's point axis
    Xs = [[Xg[..., k, i] for i in range(m)] for k in range(m)]  # [member][column] (S, npts)
    Ys = [Yg[..., k, :] for k in range(m)]  # (S, npts, 2)
    G = [[sum(Xs[k][i] * Xs[k][j] for k in range(m)) if j <= i else None for j in range(m)] for i in range(m)]
    b = [sum(Xs[k][i][..., None] * Ys[k] for k in range(m)) for i in range(m)]
    theta, pivot = cholesky_solve(_ridge(G), b, with_pivot=True)  # (S, npts, m, 2), (S, npts)
    if n_score >= K:
        r2 = _residuals(X, ypt, theta, squared=True)  # (S, npts, K)
        score = _masked_median(r2, jnp.broadcast_to(pattern.T, r2.shape), squared=True)
    else:
        sel = perm[:, :n_score]  # (npts or 1, n_score)
        r2 = _residuals(X[sel], ypt[pts[:, None], sel], theta, squared=True)  # (S, npts, n_score)
        score = _masked_median(r2, jnp.broadcast_to(jnp.arange(n_score) < n[:, None], r2.shape), squared=True)
    # a degenerate subset (repeated or collinear configurations) fits its own members exactly and any
    # neighbours at those configurations, so its median residual can be small: it never starts IRLS
    score = jnp.where(pivot < MIN_SUBSET_PIVOT, jnp.inf, score)
    best = jnp.argmin(jnp.where(jnp.isfinite(score), score, jnp.inf), axis=0)  # (npts,)
    start = jnp.take_along_axis(theta, best[None, :, None, None], axis=0)[0]
    return jnp.where(jnp.any(jnp.isfinite(score), axis=0)[:, None, None], start, fallback)


__all__ = ["ESTIMATORS", "Broyden", "BroydenState", "Fit", "broyden", "fit", "fit_huber", "fit_ls", "fit_tukey", "subset_indices"]
