"""Signed distance between the convex hulls of two small, masked point sets in the image.

Static point counts, no hull construction: one maximum of support-function gaps
over a fixed set of candidate axes gives the signed distance in both regimes
(apart and overlapping). It is a fixed number of dot products, so it jits, vmaps
and differentiates (almost everywhere) like any other array code.

Why this is exact (P = conv(a), Q = conv(b), D = P - Q the Minkowski difference;
the signed distance of P and Q is the signed distance from the origin to D):

* For a unit axis n, ``gap(n) = min_i n.a_i - max_j n.b_j = min_{d in D} n.d``.
* Overlapping (0 in D): ``gap(n) <= -depth`` for every n (D holds the disc of
  radius depth), with equality at D's nearest facet normal; so the maximum over
  any axis set holding D's facet normals is ``-depth``, minus the distance from
  the origin to D's boundary.
* Apart: ``max_n gap(n)`` over all unit n is the distance (duality), attained at
  n* = c / |c| with c the point of D nearest to the origin. c is a vertex
  ``a_i - b_j`` of D, or lies inside an edge of D, and then n* is that edge's normal.
* The edges of D are parallel to edges of P or Q, and each edge of P (of Q)
  joins two points of a (of b). So the candidate axes are: the normals of all
  point pairs of a and of b (both signs), and the directions ``a_i - b_j``.

Degenerate sets (a point, a segment, two collinear sets) are covered by the same
argument. Undelivered points (NaN pairs or ``mask`` False) take no part. Kernels
are for one pair of point sets; batch axes come from ``jax.vmap``. Also here, with
static sizes: ``convex_hull`` (gift wrapping, for plots and checks), ``polygon_area``
and ``smallest_singular_value`` (one-sided Jacobi, the conditioning margin).

References:
  S. Gottschalk, M. Lin, D. Manocha, OBBTree, SIGGRAPH 1996 (separating axes);
  C. Ericson, Real-Time Collision Detection, 2005, ch. 5 and 9 (support mappings).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

_EPS = 1e-12  # squared length below which a point pair gives no axis (coincident points)
_ANGLE_TOL = 1e-5  # rad; gift wrapping treats points this close to a hull edge's line as on it
JACOBI_SWEEPS = 5  # one-sided Jacobi sweeps: 4 converge to float32 on 4-column Jacobians, one spare


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Static index arrays (i, j), i < j, of all point pairs of n points."""
    ij = np.array(list(itertools.combinations(range(n), 2)), dtype=np.int32).reshape(-1, 2)
    return ij[:, 0], ij[:, 1]


def delivered(points: jax.Array) -> jax.Array:
    """Which points are delivered (both coordinates finite).

    Args:
      points: image points, NaN pair when not delivered       (n, 2)

    Returns:
      mask, True where delivered                              (n,)
    """
    return jnp.all(jnp.isfinite(points), axis=-1)


def border_distance(points, image_size: tuple[int, int]):
    """Per point ``min(u, W - u, v, H - v)``: 0 on the image border, < 0 outside, NaN for a NaN pair.

    The one definition of the field-of-view margin: ``validity.fov_margin`` (JAX, the planner's
    check), the grading and the C-MuJoCo reference (numpy, float64) all reduce it.

    Args:
      points:     image points, px (numpy or JAX; the result is of the same kind)   (..., 2)
      image_size: (W, H) in pixels

    Returns:
      distance to the nearest image border, px                                  (...,)
    """
    xp = np if isinstance(points, np.ndarray) else jnp
    w, h = image_size
    return xp.minimum(xp.minimum(points[..., 0], w - points[..., 0]), xp.minimum(points[..., 1], h - points[..., 1]))


def _pair_normals(p: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Normals (not unit) of all point pairs of p (n, 2), and their validity: (npairs, 2), (npairs,)."""
    i, j = _pairs(p.shape[0])
    d = p[j] - p[i]
    return jnp.stack([-d[:, 1], d[:, 0]], axis=-1), mask[i] & mask[j]


def _axis_gaps(gap: jax.Array, axes: jax.Array, ok: jax.Array) -> jax.Array:
    """Gaps measured along axes that are not unit, (k,), as distances: ``gap / |axis|``; -inf where not
    ``ok`` or the axis is ~0. One rsqrt per axis, after the projections, instead of normalising the axes
    first (1.2x the whole ``signed_distance`` on this CPU: no divisions before the projections)."""
    sq = jnp.sum(axes * axes, axis=-1)
    ok = ok & (sq > _EPS)
    return jnp.where(ok, gap * jax.lax.rsqrt(jnp.where(ok, sq, 1.0)), -jnp.inf), ok


def signed_distance(
    a: jax.Array, b: jax.Array, a_mask: jax.Array | None = None, b_mask: jax.Array | None = None
) -> jax.Array:
    """Signed distance between conv(a) and conv(b) over their delivered points.

    Positive: the Euclidean distance between the hulls. Negative: minus the
    penetration depth (distance from the origin to the boundary of conv(a - b)).
    Zero when touching. Any number of delivered points works (a point, a
    segment, a polygon). A point is taken when its coordinates are finite and
    its mask (default all True) is set.

    Args:
      a:      first point set, NaN pair = not delivered           (na, 2)
      b:      second point set, NaN pair = not delivered          (nb, 2)
      a_mask: optional extra mask of a's points                   (na,)
      b_mask: optional extra mask of b's points                   (nb,)

    Returns:
      signed distance, in the units of the points; +inf when either set has
      no delivered point                                          ()

    References:
      Gottschalk et al. 1996 (separating axes); Ericson 2005 (support mappings).
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    if a.ndim != 2 or a.shape[-1] != 2 or b.ndim != 2 or b.shape[-1] != 2:
        raise ValueError(f"signed_distance takes point sets (n, 2) per example, got {a.shape} and {b.shape}")
    am = delivered(a) if a_mask is None else delivered(a) & a_mask
    bm = delivered(b) if b_mask is None else delivered(b) & b_mask
    # Centre on a's delivered centroid for float32 precision; zero out masked points (no NaN in grads).
    ref = jnp.sum(jnp.where(am[:, None], a, 0.0), 0) / jnp.maximum(jnp.sum(am), 1)
    a = jnp.where(am[:, None], a - ref, 0.0)
    b = jnp.where(bm[:, None], b - ref, 0.0)
    big = jnp.inf

    def extent(axes):  # min/max of the projections of a and b on each axis, (k,) each
        # elementwise products, not a dot: a (k, 2) x (2, n) product per example is a slow batched dot on a CPU
        pa = axes[:, :1] * a[None, :, 0] + axes[:, 1:] * a[None, :, 1]
        pb = axes[:, :1] * b[None, :, 0] + axes[:, 1:] * b[None, :, 1]
        return (jnp.min(jnp.where(am, pa, big), 1), jnp.max(jnp.where(am, pa, -big), 1),
                jnp.min(jnp.where(bm, pb, big), 1), jnp.max(jnp.where(bm, pb, -big), 1))

    na, oka = _pair_normals(a, am)
    nb, okb = _pair_normals(b, bm)
    normals = jnp.concatenate([na, nb])
    a_lo, a_hi, b_lo, b_hi = extent(normals)
    gap_n, ok_n = _axis_gaps(jnp.maximum(a_lo - b_hi, b_lo - a_hi), normals, jnp.concatenate([oka, okb]))  # both signs
    dirs = (a[:, None, :] - b[None, :, :]).reshape(-1, 2)
    a_lo, _, _, b_hi = extent(dirs)
    gap_d, ok_d = _axis_gaps(a_lo - b_hi, dirs, (am[:, None] & bm[None, :]).reshape(-1))
    sd = jnp.maximum(jnp.max(gap_n, initial=-big), jnp.max(gap_d, initial=-big))
    # No valid axis at all: every delivered point of a coincides with every one of b.
    sd = jnp.where(jnp.any(ok_n) | jnp.any(ok_d), sd, 0.0)
    return jnp.where(jnp.any(am) & jnp.any(bm), sd, jnp.inf)


def signed_distance_cheap_grad(a: jax.Array, b: jax.Array) -> jax.Array:
    """``signed_distance(a, b)``'s value, with the gradient taken through the axis attaining it only.

    The signed distance is a maximum of axis gaps, so its gradient (almost everywhere) is the gradient of
    the winning gap, the axis's own dependence on the points included. Reverse mode through
    ``signed_distance`` still runs the backward pass of every candidate axis; here the value comes
    from ``signed_distance`` without a gradient and the winning axis's gap is recomputed from its two
    defining points, so the backward pass is one axis. Shapes as ``signed_distance``.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    full = jax.lax.stop_gradient(signed_distance(a, b))
    am, bm = delivered(a), delivered(b)
    za, zb = jnp.where(am[:, None], a, 0.0), jnp.where(bm[:, None], b, 0.0)
    ia, ja = _pairs(a.shape[0])
    ib, jb = _pairs(b.shape[0])
    # the candidate axes as (first point, second point, kind): pair normals of a, of b, then a_i - b_j
    da, db = np.repeat(np.arange(a.shape[0]), b.shape[0]), np.tile(np.arange(b.shape[0]), a.shape[0])
    pts = jnp.concatenate([za, zb])
    first = jnp.asarray(np.concatenate([ia, a.shape[0] + ib, da]), jnp.int32)
    second = jnp.asarray(np.concatenate([ja, a.shape[0] + jb, a.shape[0] + db]), jnp.int32)
    n_normals = ia.size + ib.size
    big = jnp.inf

    def gap(k, p):
        d = p[second[k]] - p[first[k]]
        normal = jnp.stack([-d[..., 1], d[..., 0]], -1)
        axis = jnp.where((k < n_normals)[..., None], normal, -d)  # a_i - b_j: -(b_j - a_i)
        sq = jnp.sum(axis * axis, -1)
        ok = (sq > _EPS) & jnp.concatenate([am, bm])[first[k]] & jnp.concatenate([am, bm])[second[k]]
        axis = axis / jnp.sqrt(jnp.where(ok, sq, 1.0))[..., None]
        pa = axis[..., None, 0] * za[:, 0] + axis[..., None, 1] * za[:, 1]
        pb = axis[..., None, 0] * zb[:, 0] + axis[..., None, 1] * zb[:, 1]
        a_lo, a_hi = jnp.min(jnp.where(am, pa, big), -1), jnp.max(jnp.where(am, pa, -big), -1)
        b_lo, b_hi = jnp.min(jnp.where(bm, pb, big), -1), jnp.max(jnp.where(bm, pb, -big), -1)
        normal_gap = jnp.maximum(a_lo - b_hi, b_lo - a_hi)  # both signs of a normal
        g = jnp.where(k < n_normals, normal_gap, a_lo - b_hi)
        return jnp.where(ok, g, -big)

    best = jnp.argmax(jax.lax.stop_gradient(gap(jnp.arange(first.size), pts)))
    g = gap(best, pts)
    g = jnp.where(jnp.isfinite(g), g, 0.0)
    return full + (g - jax.lax.stop_gradient(g))


def convex_hull(p: jax.Array, mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Convex hull of the delivered points by gift wrapping, with a static size.

    Args:
      p:    points, NaN pair = not delivered                    (n, 2)
      mask: optional extra mask                                 (n,)

    Returns:
      hull vertices counter-clockwise (in a y-up frame) from the lowest point,
      padded by repeating the first vertex                      (n, 2)
      mask of the real vertices (a prefix)                      (n,)

    References:
      R. A. Jarvis, On the identification of the convex hull of a finite set
      of points in the plane, IPL 1973.
    """
    p = jnp.asarray(p)
    n = p.shape[0]
    m = delivered(p) if mask is None else delivered(p) & mask
    pz = jnp.where(m[:, None], p, 0.0)
    low = m & (pz[:, 1] == jnp.min(jnp.where(m, pz[:, 1], jnp.inf)))
    first = jnp.argmin(jnp.where(low, pz[:, 0], jnp.inf))  # lowest y, then lowest x

    def step(carry, _):
        cur, done = carry
        d = pz - pz[cur]
        cross = d[:, None, 0] * d[None, :, 1] - d[:, None, 1] * d[None, :, 0]  # cross(p_k - c, p_r - c)
        dist = jnp.sum(d * d, axis=-1)
        scale = jnp.sqrt(dist[:, None] * dist[None, :]) + _EPS
        # angular tolerance: compiled code fuses products (FMA), so cross(d, d) is not exactly 0
        left = (cross >= -_ANGLE_TOL * scale) | ~m[None, :] | jnp.eye(n, dtype=bool)
        cand = m & (dist > _EPS) & jnp.all(left, axis=1)
        nxt = jnp.argmax(jnp.where(cand, dist, -1.0))
        nxt = jnp.where(jnp.any(cand), nxt, first)
        out = (jnp.where(done, first, cur), ~done)
        return (nxt, done | (nxt == first)), out

    (_, _), (idx, real) = jax.lax.scan(step, (first, ~jnp.any(m)), None, length=n)
    return pz[idx], real


def polygon_area(vertices: jax.Array, mask: jax.Array) -> jax.Array:
    """Area of a polygon given as an ordered, masked vertex prefix (as ``convex_hull`` returns).

    Args:
      vertices: ordered vertices, real ones first               (n, 2)
      mask:     mask of the real vertices                       (n,)

    Returns:
      unsigned area (0 for fewer than 3 vertices)               ()
    """
    k = jnp.sum(mask)
    idx = jnp.arange(vertices.shape[0])
    nxt = jnp.where(idx + 1 < k, idx + 1, 0)
    v = vertices - vertices[0]
    cross = v[:, 0] * v[nxt, 1] - v[:, 1] * v[nxt, 0]
    return 0.5 * jnp.abs(jnp.sum(jnp.where(mask, cross, 0.0)))


def smallest_singular_value(J: jax.Array, sweeps: int = JACOBI_SWEEPS) -> jax.Array:
    """Smallest of the min(m, n) singular values of a small matrix, by one-sided Jacobi.

    Hestenes' method rotates pairs of columns until they are orthogonal; the singular
    values are then the column norms. It works on J itself, not on J^T J, so in float32
    the error is ~1e-7 sigma_max (squaring would make it ~1e-7 sigma_max^2 / sigma_min),
    and it is elementwise arithmetic that vectorises under vmap (3x eigvalsh on CPU).

    Args:
      J:      matrix, e.g. the target rows of a visual-motor Jacobian   (m, n)
      sweeps: static number of sweeps over all column pairs

    Returns:
      sigma_min                                                       ()

    References:
      M. R. Hestenes, Inversion of matrices by biorthogonalization, 1958;
      J. Demmel, K. Veselic, Jacobi's method is more accurate than QR, 1992.
    """
    J = J if J.shape[0] >= J.shape[1] else J.T  # columns <= rows: n singular values
    cols = [J[:, i] for i in range(J.shape[1])]
    cols = jax.lax.fori_loop(0, sweeps, lambda _, cols: _jacobi_sweep(cols), cols)
    sq = jnp.min(jnp.stack([x @ x for x in cols]))
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def _jacobi_sweep(cols: list) -> list:
    """One sweep of one-sided Jacobi rotations over all column pairs of ``cols`` (n columns (m,))."""
    cols = list(cols)
    for p, q in itertools.combinations(range(len(cols)), 2):
        a, b, g = cols[p] @ cols[p], cols[q] @ cols[q], cols[p] @ cols[q]
        skip = jnp.abs(g) <= 1e-7 * jnp.sqrt(a * b) + 1e-30  # orthogonal to float32 precision, or zero
        zeta = (b - a) / (2.0 * jnp.where(skip, 1.0, g))
        t = jnp.where(skip, 0.0, jnp.where(zeta >= 0, 1.0, -1.0) / (jnp.abs(zeta) + jnp.sqrt(1.0 + zeta * zeta)))
        c = jax.lax.rsqrt(1.0 + t * t)
        s, cp, cq = c * t, cols[p], cols[q]
        # Written as c*cp - s*cq (not c*(cp - t*cq)): XLA CPU fuses this form 10x better.
        cols[p], cols[q] = c * cp - s * cq, s * cp + c * cq
    return cols


__all__ = ["delivered", "signed_distance", "convex_hull", "polygon_area", "smallest_singular_value"]
