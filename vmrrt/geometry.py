"""Signed distance between the convex hulls of two small, masked point sets in the image.

Static point counts, no hull construction: the separating-axis theorem over the
normals of every point pair decides overlap and gives the penetration depth, and
vertex-segment distances give the gap when the hulls are apart. All of it is a
fixed number of dot products, so it jits, vmaps and differentiates (almost
everywhere) like any other array code.

Why this is exact (P = conv(a), Q = conv(b), D = P - Q the Minkowski difference,
signed distance = signed distance from the origin to D):

* The edges of D are parallel to edges of P or of Q, and every edge of P (of Q)
  joins two points of ``a`` (of ``b``). So the normals of all point pairs of
  ``a`` and of ``b`` contain every facet normal of D.
* For any unit axis n, ``gap(n) = min_i n.a_i - max_j n.b_j = min_{d in D} n.d``.
  When D holds the origin, ``gap(n) <= -depth`` for every n, with equality at
  D's nearest facet normal; so ``max_n gap(n) = -depth`` (the penetration depth
  is the distance from the origin to D's boundary). When D misses the origin,
  some facet normal has ``gap > 0`` (the hulls are apart).
* When apart, the closest pair of points of P and Q is a vertex of one against
  an edge (or vertex) of the other; segments between any two input points lie
  inside their hull, so the minimum over all vertex-segment and vertex-vertex
  distances is the Euclidean distance between the hulls.

Pair directions (not only their normals) are axes too, so the degenerate case of
two collinear sets on one line is decided correctly. Undelivered points (NaN
pairs or ``mask`` False) take no part. Kernels are for one pair of point sets;
batch axes come from ``jax.vmap``.

References:
  S. Gottschalk, M. Lin, D. Manocha, OBBTree, SIGGRAPH 1996 (separating axes);
  C. Ericson, Real-Time Collision Detection, 2005, ch. 5 (closest points).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

_EPS = 1e-12  # squared length below which a point pair gives no axis (coincident points)
_ANGLE_TOL = 1e-5  # rad; gift wrapping treats points this close to a hull edge's line as on it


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


def _axes(p: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Unit pair normals and pair directions of one point set, with their validity.

    Returns (axes (2 * npairs, 2), ok (2 * npairs,)).
    """
    i, j = _pairs(p.shape[0])
    d = p[j] - p[i]
    sq = jnp.sum(d * d, axis=-1)
    ok = mask[i] & mask[j] & (sq > _EPS)
    d = d / jnp.sqrt(jnp.where(ok, sq, 1.0))[:, None]
    normals = jnp.stack([-d[:, 1], d[:, 0]], axis=-1)
    return jnp.concatenate([normals, d]), jnp.concatenate([ok, ok])


def _point_segment_sq(x: jax.Array, s0: jax.Array, s1: jax.Array) -> jax.Array:
    """Squared distances of points x (n, 2) to segments s0-s1 (m, 2), (n, m)."""
    d = s1 - s0
    dd = jnp.sum(d * d, axis=-1)
    w = x[:, None, :] - s0[None, :, :]
    t = jnp.clip(jnp.sum(w * d, axis=-1) / jnp.where(dd > _EPS, dd, 1.0), 0.0, 1.0)
    r = w - t[..., None] * d
    return jnp.sum(r * r, axis=-1)


def _vertex_segment_sq(x, xmask, p, pmask) -> jax.Array:
    """Smallest squared distance of the masked points x to the masked pair segments of p."""
    i, j = _pairs(p.shape[0])
    if i.size == 0:
        return jnp.inf
    sq = _point_segment_sq(x, p[i], p[j])
    ok = xmask[:, None] & (pmask[i] & pmask[j])[None, :]
    return jnp.min(jnp.where(ok, sq, jnp.inf))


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
      Gottschalk et al. 1996 (separating axes); Ericson 2005 (closest points).
    """
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    if a.ndim != 2 or a.shape[-1] != 2 or b.ndim != 2 or b.shape[-1] != 2:
        raise ValueError(f"signed_distance takes point sets (n, 2) per example, got {a.shape} and {b.shape}")
    am = delivered(a) if a_mask is None else delivered(a) & a_mask
    bm = delivered(b) if b_mask is None else delivered(b) & b_mask
    # Centre on a delivered point for float32 precision; zero out masked points (no NaN in grads).
    ref = jnp.where(jnp.any(am), jnp.sum(jnp.where(am[:, None], a, 0.0), 0) / jnp.maximum(jnp.sum(am), 1), 0.0)
    a = jnp.where(am[:, None], a - ref, 0.0)
    b = jnp.where(bm[:, None], b - ref, 0.0)

    axes_a, ok_a = _axes(a, am)
    axes_b, ok_b = _axes(b, bm)
    axes = jnp.concatenate([axes_a, axes_b])
    ok = jnp.concatenate([ok_a, ok_b])
    pa = axes @ a.T  # (naxes, na)
    pb = axes @ b.T  # (naxes, nb)
    big = jnp.inf
    a_min = jnp.min(jnp.where(am, pa, big), axis=1)
    a_max = jnp.max(jnp.where(am, pa, -big), axis=1)
    b_min = jnp.min(jnp.where(bm, pb, big), axis=1)
    b_max = jnp.max(jnp.where(bm, pb, -big), axis=1)
    gaps = jnp.maximum(a_min - b_max, b_min - a_max)
    sat = jnp.max(jnp.where(ok, gaps, -big), initial=-big)

    vv = jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    sq = jnp.minimum(
        jnp.min(jnp.where(am[:, None] & bm[None, :], vv, big)),
        jnp.minimum(_vertex_segment_sq(b, bm, a, am), _vertex_segment_sq(a, am, b, bm)),
    )
    # sqrt at 0 has an infinite derivative; guard it (touching sets get a zero gradient).
    euclid = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    apart = (sat > 0) | ~jnp.any(ok)
    sd = jnp.where(apart, euclid, sat)
    return jnp.where(jnp.any(am) & jnp.any(bm), sd, jnp.inf)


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


__all__ = ["delivered", "signed_distance", "convex_hull", "polygon_area"]
