"""Occupied space in the visual-motor space: signed margins, validity with reasons, edges.

A visual-motor point ``(q, y)`` is free when every margin clears its safety margin:

* joint limits: ``min_j min(q_j - q_low_j, q_high_j - q_j)``, rad (negative outside);
* field of view: the smallest distance of a delivered target point to the image
  border, ``min(u, W - u, v, H - v)``, px (negative outside; exactly 0 on the border);
* occlusion: the signed distance (``vmrrt.model_free.geometry.signed_distance``) between the
  hull of the delivered target points and the hull of the delivered obstacle
  points, px (negative = overlap, by the penetration depth). A hidden corner of a
  convex obstacle lies inside its outline, so the delivered corners' hull is the
  outline; with fewer than 3 delivered obstacle points occlusion cannot be decided
  and the point is ``OCCLUSION``. The test cannot know depth order, so it is
  conservative: an obstacle behind the target still counts;
* conditioning: the smallest singular value of the target rows of the local
  Jacobian, px/rad, when one is given.

A point is free iff ``margin >= threshold`` for each (exactly on the safety margin is
free). Margins are never NaN: ``UNDECIDED_PX`` where one cannot be computed (``fov_margin``
when a target point is missing; ``occlusion_margin`` with no target point or < 3 obstacle
points), ``UNBOUNDED`` where a constraint does not apply (no obstacle, no Jacobian). The
``FOV`` bit is decided on the delivered target points alone; a missing one sets ``MISSING``.

Kernels are for one example; ``check_points`` and ``check_edges`` are the batched,
jitted entry points: one compilation per spec, batch size, L and presence of Jacobians.

References:
  A. Shademan, M. Jagersand, Robust sampling-based planning for vision-based
  control (occupied space in the image); OMPL ``DiscreteMotionValidator``
  (edge checks at interpolated states, ``lastValid``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vmrrt.exported import exported_jit
from vmrrt.model_free.compile_clock import TRACES
from vmrrt.model_free.geometry import border_distance, delivered, signed_distance, smallest_singular_value
from vmrrt.types import Reason, Spec

UNDECIDED_PX = -1.0e4  # px; margin where it cannot be computed (missing readings)
UNBOUNDED = 1.0e6  # margin of a constraint that does not apply (no obstacle, no Jacobian)
DEFAULT_MIN_SINGULAR = 1.0  # px/rad; smallest singular value of the target Jacobian
CPU_CHUNK = 1024  # examples per sequential chunk on CPU (measured: 2.5x faster than one vmap at B=1e5)
ACCELERATOR_CHUNK = 1 << 20  # on GPU/TPU one wide vmap is best; chunks only bound the memory



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PointValidity:
    """Validity of visual-motor points (``check_points``). Batched: leading axis B.

    Attributes:
      valid:            no reason bit set                               (B,)
      reasons:          bit set of ``Reason`` values, int32             (B,)
      joint_margin:     distance to the nearest joint limit, rad        (B,)
      fov_margin:       distance of the target to the image border, px  (B,)
      occlusion_margin: signed target-obstacle hull distance, px        (B,)
      singular_margin:  smallest singular value of the target Jacobian  (B,)
      n_obstacle:       delivered obstacle points, int32                (B,)
    """

    valid: jax.Array
    reasons: jax.Array
    joint_margin: jax.Array
    fov_margin: jax.Array
    occlusion_margin: jax.Array
    singular_margin: jax.Array
    n_obstacle: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EdgeValidity:
    """Validity of edges checked at L interpolated points (``check_edges``). Leading axis B.

    Attributes:
      valid:            all L points free                                (B,)
      first_invalid:    fraction t of the first occupied point; 1.0 when valid (B,)
      last_valid:       t of the last free point before it (OMPL lastValid); 1.0 if valid (B,)
      reasons:          union of the reason bits along the edge, int32   (B,)
      first_reasons:    reason bits at the first occupied point, int32   (B,)
      joint_margin:     smallest joint margin along the edge, rad        (B,)
      fov_margin:       smallest FOV margin along the edge, px           (B,)
      occlusion_margin: smallest occlusion margin along the edge, px     (B,)
      singular_margin:  smallest singular value along the edge           (B,)
    """

    valid: jax.Array
    first_invalid: jax.Array
    last_valid: jax.Array
    reasons: jax.Array
    first_reasons: jax.Array
    joint_margin: jax.Array
    fov_margin: jax.Array
    occlusion_margin: jax.Array
    singular_margin: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Thresholds:
    """Safety margins a point must clear (traced: changing them never recompiles).

    Attributes:
      margin_px:    FOV and occlusion margins below this are occupied, px
      margin_rad:   joint margins below this are occupied, rad
      min_singular: singular margins below this are occupied, px/rad
      min_obstacle: fewer delivered obstacle points than this make occlusion undecidable
    """

    margin_px: jax.Array
    margin_rad: jax.Array
    min_singular: jax.Array
    min_obstacle: jax.Array


def joint_margin(q: jax.Array, q_low: jax.Array, q_high: jax.Array) -> jax.Array:
    """Distance to the nearest joint limit, negative outside the limits.

    Args:
      q:      joint angles, rad                                   (nq,)
      q_low:  lower limits                                        (nq,)
      q_high: upper limits                                        (nq,)

    Returns:
      margin, rad                                                 ()
    """
    return jnp.min(jnp.minimum(q - q_low, q_high - q))


def fov_margin(s: jax.Array, image_size: tuple[int, int]) -> jax.Array:
    """Smallest ``min(u, W - u, v, H - v)`` over the delivered target points: 0 on the border, < 0 outside.

    Args:
      s:          target points, NaN pair = missing                (nt, 2)
      image_size: (W, H) in pixels, static

    Returns:
      margin over the delivered points, px; ``UNBOUNDED`` when none ()
    """
    return jnp.min(jnp.where(delivered(s), border_distance(s, image_size), UNBOUNDED))


def occlusion_margin(s: jax.Array, o: jax.Array, min_obstacle=3) -> tuple[jax.Array, jax.Array]:
    """Signed distance between the target's and the obstacle's image hulls.

    Args:
      s:            target points, NaN pair = missing              (nt, 2)
      o:            obstacle points, NaN pair = not delivered      (nob, 2)
      min_obstacle: fewest delivered obstacle points that decide   ()

    Returns:
      margin, px: ``UNDECIDED_PX`` when no target point or fewer than
      ``min_obstacle`` obstacle points are delivered; ``UNBOUNDED`` when none can be ()
      delivered obstacle points, int32                              ()
    """
    if o.shape[0] == 0:
        return jnp.asarray(UNBOUNDED, s.dtype), jnp.int32(0)
    n_ob = jnp.sum(delivered(o)).astype(jnp.int32)
    sd = signed_distance(s, o)
    sd = jnp.where(n_ob > 0, sd, UNBOUNDED)  # min_obstacle = 0 and nothing seen: nothing hides the target
    return jnp.where((n_ob >= min_obstacle) & jnp.any(delivered(s)), sd, UNDECIDED_PX), n_ob


def singular_margin(J: jax.Array) -> jax.Array:
    """Smallest singular value of a Jacobian (0 where it holds a non-finite entry).

    Args:
      J: Jacobian of the target coordinates, px/rad               (ns, nq)

    Returns:
      sigma_min over min(ns, nq) singular values                  ()
    """
    finite = jnp.all(jnp.isfinite(J))
    return jnp.where(finite, smallest_singular_value(jnp.where(finite, J, 0.0)), 0.0)


def check_point(spec: Spec, q, y, J, th: Thresholds) -> PointValidity:
    """Margins, validity and reasons of one visual-motor point (unbatched kernel).

    Args:
      spec:         the scene spec, static
      q:            joint angles, rad                              (nq,)
      y:            readings, NaN pair = not delivered             (ny,)
      J:            local Jacobian or None                         (ny, nq) or (ns, nq)
      th:           the safety margins

    Returns:
      PointValidity with scalar fields.
    """
    lo, hi = (jnp.asarray(v, q.dtype) for v in spec.limits)
    s, o = jnp.split(y.reshape(spec.npts, 2), [spec.ntarget])
    missing = ~jnp.all(delivered(s))
    jm = joint_margin(q, lo, hi)
    fov = fov_margin(s, spec.image_size)
    occ, n_ob = occlusion_margin(s, o, th.min_obstacle)
    sig = jnp.asarray(UNBOUNDED, q.dtype) if J is None else singular_margin(J[: spec.ns])
    bit = lambda flag, r: jnp.where(flag, jnp.int32(r.value), jnp.int32(0))  # noqa: E731
    reasons = (
        bit(jm < th.margin_rad, Reason.JOINT_LIMIT)
        | bit(fov < th.margin_px, Reason.FOV)
        | bit(occ < th.margin_px, Reason.OCCLUSION)
        | bit(missing, Reason.MISSING)
        | bit(sig < th.min_singular, Reason.SINGULAR)
    )
    return PointValidity(
        valid=reasons == 0,
        reasons=reasons,
        joint_margin=jm,
        fov_margin=jnp.where(missing, UNDECIDED_PX, fov),
        occlusion_margin=occ,
        singular_margin=sig,
        n_obstacle=n_ob,
    )


def edge_points(q_a, y_a, J_a, q_b, y_b, J_b, L: int):
    """Joint angles, predicted readings and Jacobians at L points along one edge.

    ``t_k = k / (L - 1)``; ``q_t = q_a + t (q_b - q_a)``; ``y_t = y_a + J_a (q_t - q_a)``,
    blended as ``(1 - t) y_t + t (y_b + J_b (q_t - q_b))`` when ``y_b`` is given
    (``J_b`` defaults to ``J_a``). The Jacobian is ``(1 - t) J_a + t J_b`` if ``J_b``
    is given, else ``J_a``. A NaN in a row of J makes that coordinate undelivered along
    the whole edge. Shapes: q (nq,), y (ny,), J (ny, nq).

    Returns:
      t (L,), q_t (L, nq), y_t (L, ny), J_t (L, ny, nq).
    """
    t = jnp.linspace(0.0, 1.0, L, dtype=q_a.dtype)
    q_t = q_a + t[:, None] * (q_b - q_a)
    move = lambda J, dq: jnp.sum(J[None] * dq[:, None, :], -1)  # noqa: E731 - (L, ny): elementwise, not a batched dot
    y_t = y_a + move(J_a, q_t - q_a)
    if y_b is not None:
        y_end = y_b + move(J_a if J_b is None else J_b, q_t - q_b)
        y_t = (1.0 - t[:, None]) * y_t + t[:, None] * y_end
    if J_b is None:
        J_t = jnp.broadcast_to(J_a, (L,) + J_a.shape)
    else:
        J_t = (1.0 - t)[:, None, None] * J_a + t[:, None, None] * J_b
    return t, q_t, y_t, J_t


def check_edge(spec, q_a, y_a, J_a, q_b, y_b, J_b, th: Thresholds, L: int, singular: bool):
    """Validity of one edge at L interpolated points (unbatched kernel; see ``edge_points``)."""
    t, q_t, y_t, J_t = edge_points(q_a, y_a, J_a, q_b, y_b, J_b, L)
    pv = jax.vmap(lambda q, y, J: check_point(spec, q, y, J if singular else None, th))(q_t, y_t, J_t)
    valid = jnp.all(pv.valid)
    k = jnp.argmin(pv.valid)  # first False (0 when all valid, masked below)
    union = jax.lax.reduce(pv.reasons, jnp.int32(0), jax.lax.bitwise_or, (0,))
    return EdgeValidity(
        valid=valid,
        first_invalid=jnp.where(valid, 1.0, t[k]),
        last_valid=jnp.where(valid, 1.0, t[jnp.maximum(k - 1, 0)]),
        reasons=union,
        first_reasons=jnp.where(valid, 0, pv.reasons[k]),
        joint_margin=jnp.min(pv.joint_margin),
        fov_margin=jnp.min(pv.fov_margin),
        occlusion_margin=jnp.min(pv.occlusion_margin),
        singular_margin=jnp.min(pv.singular_margin),
    )


def _chunk_size() -> int:
    """Examples per chunk: CPU runs chunks in sequence so intermediates stay in cache; GPUs take it all."""
    return CPU_CHUNK if jax.default_backend() == "cpu" else ACCELERATOR_CHUNK


def _batched(kernel, *args):
    """``jax.vmap(kernel)(*args)`` over the leading axis, in chunks of ``_chunk_size()`` (``lax.map``)."""
    B = jax.tree.leaves(args)[0].shape[0]
    chunk = _chunk_size()
    if B <= chunk:
        return jax.vmap(kernel)(*args)
    k = -(-B // chunk)
    pad = lambda x: jnp.pad(x, [(0, k * chunk - B)] + [(0, 0)] * (x.ndim - 1), mode="edge")  # noqa: E731
    split = jax.tree.map(lambda x: pad(x).reshape((k, chunk) + x.shape[1:]), args)
    out = jax.lax.map(lambda xs: jax.vmap(kernel)(*xs), split)
    return jax.tree.map(lambda x: x.reshape((k * chunk,) + x.shape[2:])[:B], out)


@exported_jit(static_argnums=(0,))
def _check_points_jit(spec, q, y, J, th):
    TRACES["check_points"] += 1
    return _batched(lambda q, y, J: check_point(spec, q, y, J, th), q, y, J)


@functools.partial(jax.jit, static_argnames=("spec", "L", "singular"))
def _check_edges_jit(spec, q_a, y_a, J_a, q_b, y_b, J_b, th, L, singular):
    TRACES["check_edges"] += 1
    kernel = lambda qa, ya, Ja, qb, yb, Jb: check_edge(spec, qa, ya, Ja, qb, yb, Jb, th, L, singular)  # noqa: E731
    return _batched(kernel, q_a, y_a, J_a, q_b, y_b, J_b)


def _array(name, x, shape, rows=()):
    """x as a float array of the batched shape (``rows``: other allowed sizes of axis 1), or a ValueError."""
    x = jnp.asarray(x)
    x = x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
    want = list(shape)
    if x.ndim == len(want) and x.shape[1] in rows:
        want[1] = x.shape[1]
    if x.ndim != len(want) or any(e is not None and e != a for e, a in zip(want, x.shape)):
        raise ValueError(f"{name} must have shape ({', '.join('B' if e is None else str(e) for e in shape)}), got {x.shape}")
    return x


def thresholds(margin_px, margin_rad, min_singular, min_obstacle) -> Thresholds:
    px, rad, sig = (jnp.asarray(v, jnp.result_type(float)) for v in (margin_px, margin_rad, min_singular))
    return Thresholds(px, rad, sig, jnp.asarray(min_obstacle, jnp.int32))


def _spec_check(spec):
    if not isinstance(spec, Spec):
        raise TypeError(f"spec must be a vmrrt.types.Spec, got {type(spec).__name__}")


def check_points(
    spec: Spec, q, y, *, J=None, margin_px=5.0, margin_rad=0.05, min_singular=DEFAULT_MIN_SINGULAR, min_obstacle=3
) -> PointValidity:
    """Margins, validity and reasons for a batch of visual-motor points (jitted).

    Args:
      spec:         scene spec (static: its counts, limits and image size)
      q:            joint angles, rad                              (B, nq)
      y:            delivered readings, NaN pair = not delivered   (B, ny)
      J:            local Jacobians, or None (no SINGULAR test)    (B, ny, nq) or (B, ns, nq)
      margin_px:    pixel safety margin for FOV and occlusion
      margin_rad:   joint-limit safety margin
      min_singular: SINGULAR when the target Jacobian's sigma_min is below this, px/rad
      min_obstacle: OCCLUSION (undecidable) with fewer delivered obstacle points (issue 4: 3)

    Returns:
      PointValidity, fields (B,).

    References:
      Shademan & Jagersand (occupied space in the image).
    """
    _spec_check(spec)
    q = _array("q", q, (None, spec.nq))
    y = _array("y", y, (q.shape[0], spec.ny))
    if J is not None:
        J = _array("J", J, (q.shape[0], spec.ny, spec.nq), rows=(spec.ny, spec.ns))
    th = thresholds(margin_px, margin_rad, min_singular, min_obstacle)
    return _check_points_jit(spec, q, y, J, th)


def check_edges(
    spec: Spec, q_a, y_a, J_a, q_b, y_b=None, J_b=None, *, L: int = 16, margin_px=5.0, margin_rad=0.05,
    min_singular=DEFAULT_MIN_SINGULAR, min_obstacle=3, singular: bool = False,
) -> EdgeValidity:
    """Validity of B edges, each checked at L points with readings predicted by Jacobians (jitted).

    Readings along the edge are ``y_a + J_a (q_t - q_a)``, blended with the end
    point's prediction when ``y_b`` is given (see ``edge_points``); ``t = k / (L-1)``
    includes both end points, so a zero-length edge is valid iff its point is.

    Args:
      spec:      scene spec
      q_a, q_b:  edge end points, rad                               (B, nq)
      y_a:       readings at the start                              (B, ny)
      J_a:       Jacobian at the start                              (B, ny, nq)
      y_b:       readings at the end, or None                       (B, ny)
      J_b:       Jacobian at the end, or None                       (B, ny, nq)
      L:         interpolated points per edge (static, >= 2)
      singular:  also test the (interpolated) Jacobian's conditioning (static)
      margin_px, margin_rad, min_singular, min_obstacle: as in ``check_points``

    Returns:
      EdgeValidity, fields (B,).

    References:
      OMPL DiscreteMotionValidator::checkMotion (lastValid).
    """
    _spec_check(spec)
    if int(L) != L or L < 2:
        raise ValueError(f"L must be an integer >= 2 (points per edge, both ends included), got {L}")
    q_a = _array("q_a", q_a, (None, spec.nq))
    B = q_a.shape[0]
    y_a = _array("y_a", y_a, (B, spec.ny))
    J_a = _array("J_a", J_a, (B, spec.ny, spec.nq))
    q_b = _array("q_b", q_b, (B, spec.nq))
    y_b = None if y_b is None else _array("y_b", y_b, (B, spec.ny))
    J_b = None if J_b is None else _array("J_b", J_b, (B, spec.ny, spec.nq))
    th = thresholds(margin_px, margin_rad, min_singular, min_obstacle)
    return _check_edges_jit(spec, q_a, y_a, J_a, q_b, y_b, J_b, th, int(L), singular)


__all__ = ["UNDECIDED_PX", "UNBOUNDED", "DEFAULT_MIN_SINGULAR", "PointValidity", "EdgeValidity", "Thresholds",
           "joint_margin", "fov_margin", "occlusion_margin", "singular_margin", "check_point", "edge_points",
           "check_edge", "check_points", "check_edges"]
