"""An exact joint-space kNN index for large memories: the rows sorted by grid cell.

The memory's valid rows are binned on a regular grid of cell side ``h`` over their bounding box
(``h`` from the data's density, ``build``), their row numbers sorted by cell id (``order``), and
the occupied cells' ids sorted with their first positions (``keys``, ``start``: a sparse grid). A
query reads the rows of the ``3^nq`` cells around its own (at most ``CANDIDATES`` of them) and
keeps the ``k`` nearest. That answer is exact when the ``k``-th distance is below the query's
distance to the outside of those cells (or the search radius is), since every row beyond is
farther; otherwise (too few rows near, a dense cell, a query far outside the data) the query
falls back to the brute force (``vmrrt.model_free.memory.knn_brute``), so every answer is exact.
Ties at the ``k``-th distance may pick other rows of that distance than the brute force does.

Built in one jittable call (a sort of the capacity's rows and a brute-force kNN of ``SAMPLE`` of
them); ``Memory.add`` rebuilds it. Shapes: ``capacity`` rows.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

CANDIDATES = 2048  # rows read per query at most (the 3^nq cells around it); more: brute force for that query


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CellIndex:
    """Rows sorted by grid cell; the occupied cells sorted by id.

    Attributes:
      lo:      the grid's corner (the valid rows' smallest joint angles), rad        (nq,)
      h:       cell side, rad                                                      ()
      dims:    cells along each joint                                              (nq,) int32
      strides: a cell's id is ``sum(cell * strides)``                              (nq,) int32
      order:   row numbers sorted by cell id (rows not valid at build last)        (capacity,) int32
      keys:    ids of the occupied cells, ascending, then ``EMPTY``                 (capacity,) int32
      start:   each occupied cell's first position in ``order``; then the rows indexed (capacity + 1,) int32
    """

    lo: jax.Array
    h: jax.Array
    dims: jax.Array
    strides: jax.Array
    order: jax.Array
    keys: jax.Array
    start: jax.Array


EMPTY = np.iinfo(np.int32).max  # the id of no cell
MAX_CELLS = 2.0**30  # grid cells at most (ids are int32)
REACH = 1.2  # the cell side over the median distance to a row's K_BUILD-th neighbour
K_BUILD, SAMPLE, REFERENCE = 32, 256, 1 << 16


def build(q: jax.Array, valid: jax.Array) -> CellIndex:
    """The index of rows ``q`` (capacity, nq) where ``valid`` (capacity,).

    The cell side follows the data's own density: ``REACH`` times the median distance from ``SAMPLE``
    valid rows to their ``K_BUILD``-th nearest (brute force), so a query's ``K_BUILD`` nearest usually
    lie within its cell's neighbours whatever the memory's shape (a box, a ball, clusters)."""
    cap, nq = q.shape
    n = jnp.sum(valid)
    big = jnp.finfo(q.dtype).max
    lo = jnp.min(jnp.where(valid[:, None], q, big), axis=0)
    hi = jnp.max(jnp.where(valid[:, None], q, -big), axis=0)
    lo, hi = jnp.where(n > 0, lo, 0.0), jnp.where(n > 0, hi, 0.0)
    ext = hi - lo
    # the density: SAMPLE valid rows' distance to their K_BUILD-th nearest, measured in an even subsample
    # of REFERENCE rows as their k-th nearest for k = K_BUILD * REFERENCE / n (the same expected distance)
    rank = jnp.where(valid, jnp.cumsum(valid) - 1, cap)
    m = min(REFERENCE, cap)

    def spaced(count):  # rows of `count` valid rows evenly spaced among them
        return jnp.clip(jnp.searchsorted(rank, (jnp.arange(count) * jnp.maximum(n, 1)) // count), 0, cap - 1)

    ref, pick = spaced(m), spaced(SAMPLE)
    in_ref = jnp.arange(m) < n  # fewer valid rows than m: the first n of the subsample
    kb = jnp.clip(jnp.round(K_BUILD * jnp.minimum(m, n) / jnp.maximum(n, 1)), 1, min(K_BUILD, m)).astype(jnp.int32)
    d2 = jnp.sum((q[pick][:, None, :] - q[ref][None]) ** 2, axis=-1)
    d2 = jnp.where(in_ref[None] & (ref[None] != pick[:, None]), d2, jnp.inf)
    near = -jax.lax.top_k(-d2, min(K_BUILD, m))[0]  # (SAMPLE, K_BUILD) ascending
    rk = jnp.sqrt(near[:, kb - 1])
    rk = jnp.where(jnp.isfinite(rk), rk, jnp.max(ext))
    h = jnp.maximum(REACH * jnp.median(rk), 1e-6 * jnp.maximum(jnp.max(ext), 1e-3))

    def n_cells(h):
        return jnp.prod(jnp.floor(ext / h) + 1.0)

    h = jax.lax.while_loop(lambda h: n_cells(h) > MAX_CELLS, lambda h: h * 1.25, h)
    dims = (jnp.floor(ext / h) + 1.0).astype(jnp.int32)
    strides = jnp.concatenate([jnp.cumprod(dims[::-1])[::-1][1:], jnp.ones(1, jnp.int32)]).astype(jnp.int32)
    cell = jnp.where(valid, _cell_id(q, lo, h, dims, strides), EMPTY)
    order = jnp.argsort(cell, stable=True).astype(jnp.int32)
    sk = cell[order]
    first = jnp.concatenate([jnp.ones(1, bool), sk[1:] != sk[:-1]]) & (sk != EMPTY)
    pos = jnp.nonzero(first, size=cap, fill_value=cap)[0]
    keys = jnp.where(pos < cap, sk[jnp.minimum(pos, cap - 1)], EMPTY).astype(jnp.int32)
    start = jnp.concatenate([jnp.where(pos < cap, pos, n), n[None]]).astype(jnp.int32)
    return CellIndex(lo=lo, h=h, dims=dims, strides=strides, order=order, keys=keys, start=start)


def _cell(q, lo, h, dims):
    return jnp.clip(jnp.floor((q - lo) / h).astype(jnp.int32), 0, dims - 1)


def _cell_id(q, lo, h, dims, strides):
    return jnp.sum(_cell(q, lo, h, dims) * strides, axis=-1)


def _offsets(nq: int) -> np.ndarray:
    return np.array(list(itertools.product((-1, 0, 1), repeat=nq)), np.int32)  # (3^nq, nq)


def search(index: CellIndex, mq, mv, q, k: int, radius, exclude):
    """The ``k`` nearest rows of each query among the cells around it.

    Args:
      index:   ``CellIndex`` of the memory rows ``mq`` (capacity, nq), valid where ``mv`` (capacity,)
      q:       queries, rad                        (B, nq)
      k:       neighbours (static)
      radius:  largest distance that counts, rad   ()
      exclude: a row to skip per query, -1: none   (B,)

    Returns:
      ``(d2, idx, exact)``: squared distances and rows, nearest first (inf and -1 past the rows found)
      (B, k), and whether each query's answer is the exact one (B,).
    """
    B, nq = q.shape
    C = CANDIDATES
    c = _cell(q, index.lo, index.h, index.dims)  # (B, nq)
    nc = c[:, None, :] + jnp.asarray(_offsets(nq))[None]  # (B, 3^nq, nq)
    inside = jnp.all((nc >= 0) & (nc < index.dims), axis=-1)
    cid = jnp.where(inside, jnp.sum(nc * index.strides, axis=-1), EMPTY - 1)
    j = jnp.searchsorted(index.keys, cid).astype(jnp.int32)  # the occupied cell of that id, if any
    found = index.keys[jnp.minimum(j, index.keys.shape[0] - 1)] == cid
    begin = index.start[j]
    count = jnp.where(found, index.start[jnp.minimum(j + 1, index.start.shape[0] - 1)] - begin, 0)  # (B, 3^nq)
    ends = jnp.cumsum(count, axis=1)
    total = ends[:, -1]
    t = jnp.arange(C, dtype=jnp.int32)
    seg = jax.vmap(lambda e: jnp.searchsorted(e, t, side="right"))(ends)  # (B, C) the cell of candidate t
    seg = jnp.minimum(seg, count.shape[1] - 1)
    before = jnp.take_along_axis(ends - count, seg, axis=1)
    pos = jnp.take_along_axis(begin, seg, axis=1) + t[None] - before
    rows = index.order[jnp.clip(pos, 0, index.order.shape[0] - 1)]
    cand = mq[rows]  # (B, C, nq)
    d2 = sum((q[:, j, None] - cand[..., j]) ** 2 for j in range(nq))
    ok = (t[None] < total[:, None]) & mv[rows] & (rows != exclude[:, None])
    d2 = jnp.where(ok, d2, jnp.inf)
    kk = min(k, C)
    neg, at = jax.lax.top_k(-d2, kk)
    d2k, idx = -neg, jnp.take_along_axis(rows, at, axis=1)
    idx = jnp.where(jnp.isfinite(d2k), idx, -1)
    # every row outside the searched cells is at least this far (a side with no cells beyond: none is)
    low_face = index.lo + (c - 1).astype(q.dtype) * index.h
    high_face = index.lo + (c + 2).astype(q.dtype) * index.h
    gap = jnp.minimum(jnp.where(c >= 2, q - low_face, jnp.inf), jnp.where(c + 2 < index.dims, high_face - q, jnp.inf))
    slack = 1e-4 * index.h + 1e-5  # the binning's float rounding, with room to spare
    bound2 = jnp.square(jnp.maximum(jnp.min(gap, axis=1) - slack, 0.0))
    reach2 = jnp.minimum(d2k[:, -1], jnp.square(jnp.asarray(radius, q.dtype)))
    exact = (total <= C) & (reach2 < bound2) & (kk == k)
    return d2k, idx, exact


__all__ = ["CellIndex", "build", "search", "CANDIDATES"]
