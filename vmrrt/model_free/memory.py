"""Fixed-capacity store of raw visual-motor samples ``(q, y)`` and batched kNN in joint space.

The memory keeps what the observer delivered, NaN readings included (masked, never
imputed). Its arrays have a fixed capacity, so appending never changes shapes and never
recompiles the kernels that read it.

kNN is an exact two-stage brute force (``knn``): one fused pass computes every query-row
distance but keeps only the minimum of each group of ``g ≈ sqrt(capacity / k)`` consecutive
rows, then ``top_k`` picks the ``k`` groups of smallest minima (they hold the ``k`` nearest
rows) and the ``k`` nearest of their ``k · g`` rows. Distance work stays ``O(B · capacity ·
nq)`` but selection falls to ``O(B · (capacity / g + k · g))`` and memory to
``O(B · capacity / g)``; its cost grows with the capacity, not the neighbourhood. A memory of
at least ``INDEX_CAPACITY`` rows also carries an exact grid index (``vmrrt.model_free.cell_index``,
built by ``create``/``from_samples``, rebuilt by ``add``), which ``knn`` reads first: a query
then costs its neighbourhood's rows, and falls back to the brute force where the index cannot
prove its answer (``benchmarks/run.py --only knn`` measures both).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vmrrt.model_free import cell_index
from vmrrt.model_free.cell_index import CellIndex

INDEX_CAPACITY = 1 << 18  # memories of this many rows or more carry a CellIndex (below, brute force is as fast: bench knn)


def _static():
    return dataclasses.field(metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Memory:
    """Raw samples as delivered by an observer, in fixed-capacity arrays.

    Attributes:
      q:        joint angles, rad (rows past ``count`` are zeros)           (capacity, nq)
      y:        readings, NaN where not delivered, pixels                  (capacity, ny)
      valid:    the row holds a sample (filled, finite ``q``)              (capacity,)
      count:    number of rows filled                                      ()
      capacity: number of rows (static)
      nq, ny:   sizes (static)
      index:    the rows' ``CellIndex`` (capacity >= ``INDEX_CAPACITY``; else None): ``add`` and a
                ``replace`` of ``q`` or ``valid`` rebuild it
    """

    q: jax.Array
    y: jax.Array
    valid: jax.Array
    count: jax.Array
    capacity: int = _static()
    nq: int = _static()
    ny: int = _static()
    index: CellIndex | None = None

    @classmethod
    def create(cls, capacity: int, nq: int, ny: int, dtype=jnp.float32) -> "Memory":
        """An empty memory of ``capacity`` rows for ``nq`` joints and ``ny`` coordinates."""
        if int(capacity) < 1:
            raise ValueError(f"memory capacity must be >= 1, got {capacity}")
        if int(nq) < 1 or int(ny) < 2 or int(ny) % 2:
            raise ValueError(f"memory needs nq >= 1 and an even ny >= 2 (u, v per point), got nq={nq}, ny={ny}")
        capacity, nq, ny = int(capacity), int(nq), int(ny)
        return cls(
            q=jnp.zeros((capacity, nq), dtype),
            y=jnp.full((capacity, ny), jnp.nan, dtype),
            valid=jnp.zeros((capacity,), bool),
            count=jnp.zeros((), jnp.int32),
            capacity=capacity,
            nq=nq,
            ny=ny,
        ).indexed()

    def indexed(self) -> "Memory":
        """This memory with its ``CellIndex`` (re)built when its capacity is at least ``INDEX_CAPACITY``."""
        if self.capacity < INDEX_CAPACITY:
            return self
        return self.replace(index=_build_index(self.q, self.valid))

    @classmethod
    def from_samples(cls, q, y, capacity: int | None = None) -> "Memory":
        """A memory holding the samples ``q`` (n, nq), ``y`` (n, ny); capacity defaults to n.

        Built on the host and transferred once: no compilation for any ``n`` (``add`` is an
        eager scatter, compiled once per row count)."""
        q, y = np.asarray(q, np.float32), np.asarray(y, np.float32)
        if q.ndim != 2 or y.ndim != 2 or y.shape[0] != q.shape[0]:
            raise ValueError(f"from_samples expects q (n, nq) and y (n, ny), got {q.shape} and {y.shape}")
        n = q.shape[0]
        cap = n if capacity is None else int(capacity)
        if n > cap:
            raise ValueError(f"memory overflow: {n} samples for capacity {cap}")
        empty = cls.create(cap, q.shape[1], y.shape[1])  # validates the sizes
        ok = np.all(np.isfinite(q), axis=1)
        mq, my, mv = np.zeros((cap, q.shape[1]), np.float32), np.full((cap, y.shape[1]), np.nan, np.float32), np.zeros(cap, bool)
        mq[:n], my[:n], mv[:n] = np.where(ok[:, None], q, 0.0), y, ok
        return empty.replace(q=jnp.asarray(mq), y=jnp.asarray(my), valid=jnp.asarray(mv),
                             count=jnp.asarray(n, jnp.int32))  # an indexed memory's replace rebuilds the index

    @property
    def npts(self) -> int:
        return self.ny // 2

    def replace(self, **kw) -> "Memory":
        """A copy with fields replaced; new ``q`` or ``valid`` rebuild the index (a stale one would miss rows)."""
        out = dataclasses.replace(self, **kw)
        if out.index is not None and "index" not in kw and ("q" in kw or "valid" in kw):
            return out.indexed()
        return out

    def add(self, q: jax.Array, y: jax.Array) -> "Memory":
        """Appends samples ``q`` (n, nq), ``y`` (n, ny) and returns the grown memory.

        Array shapes never change. Called eagerly, adding beyond capacity raises
        ``ValueError``; under ``jit`` (count traced) the rows that do not fit are dropped
        and ``count`` saturates at ``capacity``.
        """
        q, y = jnp.asarray(q, self.q.dtype), jnp.asarray(y, self.y.dtype)
        if q.ndim == 1 and y.ndim == 1:
            q, y = q[None], y[None]
        if q.ndim != 2 or q.shape[1] != self.nq or y.shape != (q.shape[0], self.ny):
            raise ValueError(
                f"memory.add expects q (n, {self.nq}) and y (n, {self.ny}), got {q.shape} and {y.shape}"
            )
        n = q.shape[0]
        if not isinstance(self.count, jax.core.Tracer):
            if int(self.count) + n > self.capacity:
                raise ValueError(
                    f"memory overflow: adding {n} samples to {int(self.count)} of capacity {self.capacity}"
                )
        rows = self.count + jnp.arange(n, dtype=jnp.int32)
        ok = jnp.all(jnp.isfinite(q), axis=1)
        return self.replace(
            q=self.q.at[rows].set(jnp.where(ok[:, None], q, 0.0), mode="drop"),
            y=self.y.at[rows].set(y, mode="drop"),
            valid=self.valid.at[rows].set(ok, mode="drop"),
            count=jnp.minimum(self.count + n, self.capacity).astype(jnp.int32),
        )


@jax.jit
def _build_index(q, valid) -> CellIndex:
    return cell_index.build(q, valid)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Neighbors:
    """The ``k`` nearest memory samples of each query, nearest first.

    Attributes:
      idx:         memory row, -1 where ``mask`` is False            (B, k)
      dist:        joint-space distance, rad; inf where not ``mask``  (B, k)
      mask:        a real neighbour within the radius                 (B, k)
      point_count: neighbours with a valid (finite) reading per point (B, npts)
    """

    idx: jax.Array
    dist: jax.Array
    mask: jax.Array
    point_count: jax.Array


def _group_size(capacity: int, k: int) -> int:
    """Rows per group of the two-stage kNN: the power of two nearest sqrt(capacity / k), in [4, 32]."""
    g = max(capacity / max(k, 1), 1.0) ** 0.5
    return int(min(max(2 ** round(np.log2(g)), 4), 32))


def knn(
    memory: Memory,
    q: jax.Array,
    k: int,
    radius: float | jax.Array = jnp.inf,
    exclude: jax.Array | None = None,
    chunk: int | None = None,
    group: int | None = None,
) -> Neighbors:
    """Batched, radius-limited k-nearest neighbours in joint space, exact: the memory's ``CellIndex``
    where it has one (queries it cannot answer exactly, and all of them under ``vmap``, where
    ``lax.switch`` runs every branch, go to the brute force), else the two-stage brute force
    (``knn_brute``).

    The brute force: memory rows are taken in consecutive groups of ``group`` rows. Stage 1 computes every
    query-row distance but keeps only each group's smallest, in one fused elementwise pass
    (the memory laid out group-major, so the minimum over a group is a running ``minimum``
    of contiguous arrays; nothing of size ``B · capacity`` is stored). Stage 2 selects the
    ``k`` groups of smallest minima: each of the ``k`` nearest rows lies in one of them (a
    row in another group has ``k`` distinct rows, the selected groups' minima, no farther),
    so the ``k`` nearest of those ``k · group`` candidates, recomputed by the same formula,
    are the answer. ``top_k`` then runs over ``capacity / group + k · group`` values per query
    instead of ``capacity``.

    Args:
      memory:  the sample store
      q:       query joint angles, rad                                  (B, nq)
      k:       neighbours per query (static), at most ``memory.capacity``
      radius:  largest joint-space distance of a neighbour, rad
      exclude: a memory row to skip per query (e.g. the query's own), -1 for none (B,)
      chunk:   memory rows per stage-1 step (static; None: the whole memory in one step,
               which stores ``B · capacity / group`` minima)
      group:   rows per group (static; None: a power of two near ``sqrt(capacity / k)``)

    Returns:
      ``Neighbors``.
    """
    q = jnp.asarray(q, memory.q.dtype)
    if q.ndim != 2 or q.shape[1] != memory.nq:
        raise ValueError(f"knn expects q of shape (B, {memory.nq}), got {q.shape}")
    if not 1 <= k <= memory.capacity:
        raise ValueError(f"knn needs 1 <= k <= memory capacity ({memory.capacity}), got k={k}")
    B, nq = q.shape
    exclude = jnp.full((B,), -1, jnp.int32) if exclude is None else jnp.asarray(exclude, jnp.int32)
    if exclude.shape != (B,):
        raise ValueError(f"knn expects exclude of shape ({B},), got {exclude.shape}")
    if memory.index is None:
        d2, idx = knn_brute(memory, q, k, exclude, chunk, group)
    else:
        d2, idx, exact = cell_index.search(memory.index, memory.q, memory.valid, q, k, radius, exclude)
        d2, idx = _brute_where(~exact, memory, q, k, exclude, chunk, group, d2, idx)
    radius = jnp.asarray(radius, q.dtype)
    mask = jnp.isfinite(d2) & (d2 <= radius**2)
    idx = jnp.where(mask, idx, -1)
    dist = jnp.where(mask, jnp.sqrt(jnp.where(mask, d2, 0.0)), jnp.inf)
    yk = memory.y[jnp.maximum(idx, 0)].reshape(B, k, memory.npts, 2)
    point_count = jnp.sum(mask[..., None] & jnp.all(jnp.isfinite(yk), axis=-1), axis=1)
    return Neighbors(idx, dist, mask, point_count.astype(jnp.int32))


def _brute_where(miss, memory: Memory, q, k, exclude, chunk, group, d2, idx):
    """``(d2, idx)`` with the queries ``miss`` (B,) answered by ``knn_brute``: none, up to B / 8 of them
    compacted into one call, or all."""
    B = q.shape[0]
    F = max(1, B // 8)
    n = jnp.sum(miss)

    def few(_):
        sel = jnp.nonzero(miss, size=F, fill_value=0)[0]
        bd2, bidx = knn_brute(memory, q[sel], k, exclude[sel], chunk, group)
        at = jnp.where(jnp.arange(F) < n, sel, B)
        return d2.at[at].set(bd2, mode="drop"), idx.at[at].set(bidx, mode="drop")

    def every(_):
        bd2, bidx = knn_brute(memory, q, k, exclude, chunk, group)
        return jnp.where(miss[:, None], bd2, d2), jnp.where(miss[:, None], bidx, idx)

    branch = jnp.where(n == 0, 0, jnp.where(n <= F, 1, 2))
    return jax.lax.switch(branch, [lambda _: (d2, idx), few, every], None)


def knn_brute(memory: Memory, q, k: int, exclude, chunk: int | None = None, group: int | None = None):
    """The two-stage brute force of ``knn`` (its docstring): squared distances and rows of the ``k``
    nearest valid rows, nearest first, inf where fewer (B, k) each; no radius."""
    B, nq = q.shape
    g = _group_size(memory.capacity, k) if group is None else int(group)
    g = max(1, min(g, memory.capacity))
    ngroups = -(-memory.capacity // g)
    per_step = ngroups if chunk is None else max(1, min(int(chunk) // g, ngroups))  # groups per stage-1 step
    nsteps = -(-ngroups // per_step)
    pad = nsteps * per_step * g - memory.capacity
    mq = jnp.pad(memory.q, ((0, pad), (0, 0))).reshape(-1, g, nq)  # (groups, g, nq)
    mv = jnp.pad(memory.valid, (0, pad)).reshape(-1, g)  # (groups, g)
    qc = [q[:, j, None] for j in range(nq)]  # (B, 1) each
    ex = exclude[:, None]

    def dist2(cols, rows, ok):
        """Squared distances of the queries to rows with coordinates ``cols`` (nq arrays broadcast to (B, ...))."""
        d2 = sum((qc[j] - cols[j]) ** 2 for j in range(nq))
        return jnp.where(ok & (rows != ex), d2, jnp.inf)

    # Stage 1: group minima (B, groups). Layout (steps, g, nq, groups per step).
    lay = mq.reshape(nsteps, per_step, g, nq).transpose(0, 2, 3, 1)
    vlay = mv.reshape(nsteps, per_step, g).transpose(0, 2, 1)

    def group_min(s, cq, cv):
        first = (s * per_step + jnp.arange(per_step, dtype=jnp.int32)) * g  # first row of each group
        out = None
        for i in range(g):
            d2 = dist2([cq[i, j][None] for j in range(nq)], (first + i)[None], cv[i][None])
            out = d2 if out is None else jnp.minimum(out, d2)
        return out  # (B, per_step)

    if nsteps == 1:
        gmin = group_min(0, lay[0], vlay[0])
    else:
        gmin = jax.lax.map(lambda a: group_min(*a), (jnp.arange(nsteps), lay, vlay))
        gmin = jnp.moveaxis(gmin, 0, 1).reshape(B, nsteps * per_step)
    gmin = gmin[:, :ngroups]

    # Stage 2: the k groups of smallest minima; their rows' distances; the k nearest.
    kg = min(k, ngroups)
    if kg < ngroups:
        gid = jax.lax.top_k(-gmin, kg)[1]
    else:
        gid = jnp.broadcast_to(jnp.arange(ngroups, dtype=jnp.int32), (B, ngroups))
    rows = (gid[:, :, None] * g + jnp.arange(g, dtype=jnp.int32)).reshape(B, kg * g)
    cand = mq[gid].reshape(B, kg * g, nq)
    d2c = dist2([cand[..., j] for j in range(nq)], rows, mv.reshape(-1)[rows])
    neg, pos = jax.lax.top_k(-d2c, k)
    return -neg, jnp.take_along_axis(rows, pos, axis=1)


def knn_reference(q_mem: np.ndarray, valid: np.ndarray, q: np.ndarray, k: int, radius: float = np.inf):
    """Plain NumPy kNN (indices (B, k), -1 beyond the radius); for tests and small memories."""
    d = np.linalg.norm(q[:, None, :] - q_mem[None], axis=-1)
    d[:, ~valid] = np.inf
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    dk = np.take_along_axis(d, idx, axis=1)
    return np.where(dk <= radius, idx, -1), dk


__all__ = ["Memory", "Neighbors", "knn", "knn_brute", "knn_reference", "INDEX_CAPACITY"]
