"""Slow, obviously correct float64 references for vmrrt.geometry and vmrrt.validity.

Plain loops over NumPy float64 scalars; polygons through shapely. Each function
handles one example.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import MultiPoint, Point

from vmrrt.types import Reason

UNDECIDED_PX = -1.0e4  # mirrors vmrrt.validity: margin where it cannot be computed
UNBOUNDED = 1.0e6  # mirrors vmrrt.validity: margin of a constraint that does not apply


def delivered_points(p) -> np.ndarray:
    """The rows of p (n, 2) whose both coordinates are finite, float64."""
    p = np.asarray(p, np.float64)
    return np.array([row for row in p if np.isfinite(row[0]) and np.isfinite(row[1])]).reshape(-1, 2)


def hull(p):
    """Shapely convex hull (Point, LineString or Polygon) of the delivered points."""
    return MultiPoint([tuple(r) for r in delivered_points(p)]).convex_hull


def signed_distance(a, b) -> float:
    """Shapely distance when apart, else minus the origin's distance to the boundary of conv(a - b)."""
    a, b = delivered_points(a), delivered_points(b)
    if len(a) == 0 or len(b) == 0:
        return np.inf
    d = hull(a).distance(hull(b))
    if d > 0:
        return float(d)
    diff = MultiPoint([(x[0] - z[0], x[1] - z[1]) for x in a for z in b]).convex_hull
    boundary = diff.exterior if diff.geom_type == "Polygon" else diff
    return -float(boundary.distance(Point(0.0, 0.0)))


def joint_margin(q, q_low, q_high) -> float:
    m = np.inf
    for j in range(len(q)):
        m = min(m, float(q[j]) - float(q_low[j]), float(q_high[j]) - float(q[j]))
    return m


def fov_margin(s, image_size) -> float:
    """Smallest min(u, W-u, v, H-v) over the delivered target points (UNBOUNDED if none)."""
    w, h = image_size
    m = UNBOUNDED
    for u, v in np.asarray(s, np.float64):
        if np.isfinite(u) and np.isfinite(v):
            m = min(m, u, w - u, v, h - v)
    return float(m)


def singular_margin(J) -> float:
    J = np.asarray(J, np.float64)
    if not np.all(np.isfinite(J)):
        return 0.0
    return float(np.linalg.svd(J, compute_uv=False)[min(J.shape) - 1])


def check_point(spec, q, y, J=None, margin_px=5.0, margin_rad=0.05, min_singular=1.0) -> dict:
    """Margins and reason bits of one point, following the rules in vmrrt.validity's docstring."""
    pts = np.asarray(y, np.float64).reshape(spec.npts, 2)
    s, o = pts[: spec.ntarget], pts[spec.ntarget :]
    n_s = len(delivered_points(s))
    n_o = len(delivered_points(o))
    missing = n_s < spec.ntarget
    jm = joint_margin(q, spec.q_low, spec.q_high)
    fov = fov_margin(s, spec.image_size)
    if spec.nobstacle == 0:
        occ = UNBOUNDED
    elif n_o < 3 or n_s == 0:
        occ = UNDECIDED_PX
    else:
        occ = signed_distance(s, o)
    sig = UNBOUNDED if J is None else singular_margin(np.asarray(J)[: spec.ns])
    reasons = 0
    if jm < margin_rad:
        reasons |= Reason.JOINT_LIMIT
    if fov < margin_px:
        reasons |= Reason.FOV
    if occ < margin_px:
        reasons |= Reason.OCCLUSION
    if missing:
        reasons |= Reason.MISSING
    if sig < min_singular:
        reasons |= Reason.SINGULAR
    return dict(
        valid=reasons == 0,
        reasons=int(reasons),
        joint_margin=jm,
        fov_margin=UNDECIDED_PX if missing else fov,
        occlusion_margin=occ,
        singular_margin=sig,
        n_obstacle=n_o,
    )


def random_convex_pair(rng: np.random.Generator, kind: str, na: int = 4, nb: int = 8):
    """Two random point sets in image coordinates whose hulls are 'separated', 'overlapping',
    'nested' (one hull inside the other) or 'touching' (distance 0 up to float64 rounding)."""
    centre = rng.uniform(100.0, 540.0, 2)
    ra, rb = rng.uniform(5.0, 80.0, 2)
    a = centre + ra * _blob(rng, na)
    if kind == "nested":  # points of one set are convex combinations of the other's
        if rng.random() < 0.5:  # obstacle inside the target's hull
            return a, rng.dirichlet(np.ones(na), nb) @ a
        b = centre + rb * _blob(rng, nb)  # target inside the obstacle's hull
        return rng.dirichlet(np.ones(nb), na) @ b, b
    b = rb * _blob(rng, nb)
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    if kind == "overlapping":  # one obstacle point inside the target's hull, the rest anywhere
        return a, b - b[0] + rng.dirichlet(np.ones(na)) @ a
    b = b + centre + direction * (ra + rb + rng.uniform(1.0, 60.0))
    if kind == "separated":
        return a, b
    if kind == "touching":
        from shapely.ops import nearest_points

        pa, pb = nearest_points(hull(a), hull(b))
        return a, b + np.array([pa.x - pb.x, pa.y - pb.y])
    raise ValueError(f"unknown kind {kind!r}")


def _blob(rng, n):
    """n points in convex-ish position: a random ellipse with jittered angles and radii."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(0.6, 1.0, n)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
    stretch = np.diag(rng.uniform(0.3, 1.0, 2))
    c, s = np.cos(t := rng.uniform(0, np.pi)), np.sin(t)
    return pts @ stretch @ np.array([[c, -s], [s, c]])
