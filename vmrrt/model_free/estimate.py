"""The batched entry point: robust Jacobians, predictions and outlier labels for B queries.

``estimate_jacobians`` is one compiled call per (batch size, k, estimator, memory
capacity): kNN in the memory, a robust fit per neighbourhood (``vmrrt.model_free.jacobian.fit``),
the prediction at each query, and the label of the query's own measurement when given.
Memory contents, radius, thresholds and keys are traced, so a growing memory never
recompiles it.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vmrrt.model_free.jacobian import ESTIMATORS, MIN_SCALE_PX, N_SCORE, fit
from vmrrt.model_free.memory import Memory, knn

OUTLIER_THRESHOLD = 5.0  # standardised residual (pixel distance / scale) above which a reading is an outlier
MAX_COND = 1e3  # neighbourhood condition number above which the estimate is flagged degenerate
# Queries fitted together in one step of the batched call. Each robust fit's intermediates (per point and
# minimal subset: normal equations, Cholesky factors, residuals) are materialised by XLA's CPU backend as
# arrays over the whole chunk; 256 queries keep them nearer the caches, with the same estimates bit for bit.
# On this shared 2-core CPU (Tukey, memory 1e4, K = 32, repeats interleaved against 1024): 22-26 % less time
# per fit on complete data in two runs at B = 2048-4096, 2 % in benchmarks/results/fits_cpu.json (B = 4096,
# load 5-7.6); 4-5 % on gappy data.
QUERY_CHUNK = 256


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Estimate:
    """Everything the planner needs per query sample.

    Attributes:
      J:               Jacobian estimate ∂y/∂q; zero rows where not point_ok (B, ny, nq)
      y_pred:          fitted reading at the query, NaN where not point_ok  (B, ny)
      point_ok:        >= nq + 1 neighbours hold a valid reading of the point (B, npts)
      point_count:     neighbours holding a valid reading of the point      (B, npts)
      n_neighbors:     neighbours found within the radius                   (B,)
      neighbor_idx:    their memory rows, nearest first, -1 for none        (B, k)
      neighbor_dist:   their joint-space distances, rad (inf for none)      (B, k)
      neighbor_inlier: some reading, and every one within threshold of the fit (B, k)
      scale:           robust residual scale per point, pixels              (B, npts)
      cond:            condition number of the neighbours' joint offsets    (B,)
      degenerate:      cond > max_cond or no point_ok (estimate unreliable) (B,)
      residual:        largest standardised residual of the query's reading (B,)
      labelled:        a label was computed (y given, some point readable)  (B,)
      outlier:         labelled and residual > threshold                    (B,)
    """

    J: jax.Array
    y_pred: jax.Array
    point_ok: jax.Array
    point_count: jax.Array
    n_neighbors: jax.Array
    neighbor_idx: jax.Array
    neighbor_dist: jax.Array
    neighbor_inlier: jax.Array
    scale: jax.Array
    cond: jax.Array
    degenerate: jax.Array
    residual: jax.Array
    labelled: jax.Array
    outlier: jax.Array


def estimate_one(key, memory: Memory, q0, y0, nb_idx, nb_mask, threshold, max_cond, *, estimator, n_subsets, n_iter,
                 n_score=N_SCORE, min_scale=MIN_SCALE_PX, shared_subsets=False):
    """Fit of one query's neighbourhood and the label of its reading ``y0`` (NaN: none).

    Unbatched kernel (``q0`` (nq,), ``y0`` (ny,), ``nb_idx``/``nb_mask`` (k,)); returns
    a dict of the ``Estimate`` fields other than the neighbour indices and counts.
    ``shared_subsets``: see ``vmrrt.model_free.jacobian.fit`` (its precondition is the caller's).
    """
    rows = jnp.maximum(nb_idx, 0)
    f = fit(
        key, memory.q[rows] - q0, memory.y[rows], nb_mask,
        estimator=estimator, n_subsets=n_subsets, n_iter=n_iter, n_score=n_score, min_scale=min_scale,
        shared_subsets=shared_subsets,
    )
    npts = memory.npts
    y_pred = jnp.where(jnp.repeat(f.point_ok, 2), f.y0, jnp.nan)
    d = jnp.linalg.norm((y0 - f.y0).reshape(npts, 2), axis=-1)
    readable = f.point_ok & jnp.isfinite(d)
    u = jnp.where(readable, d / f.scale, 0.0)
    residual = jnp.max(u)
    labelled = jnp.any(readable)
    read = f.u < 1e29  # the neighbour's reading of the point took part in the fit
    inlier = nb_mask & jnp.any(read, axis=1) & jnp.all(~read | (f.u <= threshold), axis=1)
    return dict(
        J=f.J, y_pred=y_pred, point_ok=f.point_ok, neighbor_inlier=inlier, scale=f.scale, cond=f.cond,
        degenerate=(f.cond > max_cond) | ~jnp.any(f.point_ok), residual=residual, labelled=labelled,
        outlier=labelled & (residual > threshold),
    )


@functools.lru_cache(maxsize=64)
def _compiled(k: int, estimator: str, n_subsets: int, n_iter: int, query_chunk: int, memory_chunk, n_score: int = N_SCORE):
    kernel = functools.partial(estimate_one, estimator=estimator, n_subsets=n_subsets, n_iter=n_iter, n_score=n_score)

    def run(memory, q, y, exclude, key, radius, threshold, max_cond, min_scale):
        B = q.shape[0]
        bc = min(query_chunk, B)
        nblk = -(-B // bc)
        pad = nblk * bc - B
        keys = jax.random.split(key, B)  # one per query, whatever the chunking
        if pad:
            keys = jnp.concatenate([keys, jnp.repeat(keys[:1], pad, axis=0)])
        padded = [jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)) for a in (q, y, exclude)]
        xs = [a.reshape((nblk, bc) + a.shape[1:]) for a in padded + [keys]]

        def block(args):
            qb, yb, eb, kb = args
            nb = knn(memory, qb, k, radius, eb, chunk=memory_chunk)
            n_nb = nb.mask.sum(1).astype(jnp.int32)

            def fits(shared):
                return jax.vmap(
                    lambda *a: kernel(*a[:-1], min_scale=a[-1], shared_subsets=shared),
                    in_axes=(0, None, 0, 0, 0, 0, None, None, None),
                )(kb, memory, qb, yb, nb.idx, nb.mask, threshold, max_cond, min_scale)

            if estimator == "ls":
                out = fits(False)
            else:
                # Every fitted point read at every neighbour (no NaN among them): one set of minimal
                # subsets per query serves all its points (``fit``'s shared_subsets), the same fit.
                shared = jnp.all((nb.point_count == n_nb[:, None]) | (nb.point_count <= memory.nq))
                out = jax.lax.cond(shared, lambda: fits(True), lambda: fits(False))
            out.update(neighbor_idx=nb.idx, neighbor_dist=nb.dist, point_count=nb.point_count, n_neighbors=n_nb)
            return out

        out = jax.lax.map(block, xs)
        out = {name: v.reshape((nblk * bc,) + v.shape[2:])[:B] for name, v in out.items()}
        return Estimate(**out)

    return jax.jit(run)


def estimate_jacobians(
    memory: Memory,
    q: jax.Array,
    y: jax.Array | None = None,
    *,
    k: int = 32,
    estimator: str = "tukey",
    radius: float | None = None,
    key: jax.Array | None = None,
    exclude: jax.Array | None = None,
    threshold: float = OUTLIER_THRESHOLD,
    max_cond: float = MAX_COND,
    min_scale: float = MIN_SCALE_PX,
    n_subsets: int = 16,
    n_iter: int = 8,
    n_score: int = N_SCORE,
    query_chunk: int = QUERY_CHUNK,
    memory_chunk: int | None = None,
) -> Estimate:
    """Robust visual-motor Jacobians at ``B`` query configurations, in one compiled call.

    Args:
      memory:      the raw samples (``vmrrt.model_free.memory.Memory``)
      q:           query joint angles, rad                                   (B, nq)
      y:           the queries' own readings to label, NaN pairs allowed     (B, ny)
                   (labelling a memory sample? pass its row as ``exclude``, or it is
                   its own nearest neighbour and pulls the fit towards itself)
      k:           neighbours per query, nq + 1 <= k <= capacity
      estimator:   "ls", "huber" or "tukey"
      radius:      largest neighbour distance in joint space, rad (None: unlimited)
      key:         PRNG key for the robust start (None: ``jax.random.key(0)``)
      exclude:     memory row to leave out per query, e.g. the query's own, -1: none (B,)
      threshold:   standardised residual above which a reading is an outlier
      max_cond:    condition number above which a neighbourhood is degenerate
      min_scale:   floor of the robust residual scale, pixels (``vmrrt.model_free.jacobian.MIN_SCALE_PX``):
                   a reading is an outlier only beyond ``threshold * max(scale, min_scale)``
      n_score:     nearest valid neighbours whose median residual scores a minimal subset
      n_subsets:   random minimal subsets of the high-breakdown start
      n_iter:      IRLS iterations
      query_chunk: queries processed together (bounds device memory; ``QUERY_CHUNK``, see there)
      memory_chunk: memory rows per kNN stage-1 step (None: all at once; see ``vmrrt.model_free.memory.knn``)

    Returns:
      ``Estimate``.

    References:
      A. Shademan, A.-M. Farahmand, M. Jägersand, *Robust Jacobian estimation for
      uncalibrated visual servoing*, ICRA 2010.
    """
    if not isinstance(memory, Memory):
        raise ValueError(f"estimate_jacobians expects a vmrrt Memory, got {type(memory).__name__}")
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; expected one of {ESTIMATORS}")
    q = jnp.asarray(q, memory.q.dtype)
    if q.ndim != 2 or q.shape[1] != memory.nq or q.shape[0] < 1:
        raise ValueError(f"estimate_jacobians expects q of shape (B, {memory.nq}) with B >= 1, got {q.shape}")
    B = q.shape[0]
    if not memory.nq + 1 <= k <= memory.capacity:
        raise ValueError(f"k must satisfy nq + 1 = {memory.nq + 1} <= k <= memory capacity {memory.capacity}, got {k}")
    if y is None:
        y = jnp.full((B, memory.ny), jnp.nan, memory.y.dtype)
    y = jnp.asarray(y, memory.y.dtype)
    if y.shape != (B, memory.ny):
        raise ValueError(f"estimate_jacobians expects y of shape ({B}, {memory.ny}) to match q, got {y.shape}")
    exclude = jnp.full((B,), -1, jnp.int32) if exclude is None else jnp.asarray(exclude, jnp.int32)
    if exclude.shape != (B,):
        raise ValueError(f"estimate_jacobians expects exclude of shape ({B},), got {exclude.shape}")
    radius = jnp.inf if radius is None else float(radius)
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    if n_subsets < 1 or n_iter < 0 or n_score < 1 or query_chunk < 1 or (memory_chunk is not None and memory_chunk < 1):
        raise ValueError("n_subsets, n_score, query_chunk and memory_chunk must be >= 1 and n_iter >= 0")
    key = jax.random.key(0) if key is None else key
    run = _compiled(int(k), estimator, int(n_subsets), int(n_iter), int(query_chunk),
                    None if memory_chunk is None else int(memory_chunk), int(n_score))
    if not min_scale > 0:
        raise ValueError(f"min_scale must be > 0, got {min_scale}")
    return run(memory, q, y, exclude, key, jnp.float32(radius), jnp.float32(threshold), jnp.float32(max_cond),
               jnp.float32(min_scale))


__all__ = ["Estimate", "MAX_COND", "OUTLIER_THRESHOLD", "QUERY_CHUNK", "estimate_jacobians", "estimate_one"]
