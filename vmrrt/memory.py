"""Fixed-capacity store of raw visual-motor samples ``(q, y)`` and batched kNN in joint space.

The memory keeps what the observer delivered, NaN readings included (masked, never
imputed). Its arrays have a fixed capacity, so appending never changes shapes and never
recompiles the kernels that read it.

kNN is chunked brute force: ``O(B · capacity · nq)`` distance work, a running top-k merge
per chunk, and ``O(B · chunk)`` memory. It serves 1e3–1e6 samples, but its cost grows with
the capacity, not with the neighbourhood: on one H100 the whole Tukey estimate falls from
~4e5/s at memory 1e4 to ~1e5/s at 1e5 (kNN-bound), and a 1e6 memory would be ~1e4/s. Past
~1e5 samples, a spatial index over the filled samples would replace it: a uniform grid in
joint space with cells of the kNN radius (fixed-size cell lists, so shapes stay static),
or a k-d tree rebuilt on the host as the memory grows.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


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
    """

    q: jax.Array
    y: jax.Array
    valid: jax.Array
    count: jax.Array
    capacity: int = _static()
    nq: int = _static()
    ny: int = _static()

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
        )

    @classmethod
    def from_samples(cls, q, y, capacity: int | None = None) -> "Memory":
        """A memory holding the samples ``q`` (n, nq), ``y`` (n, ny); capacity defaults to n."""
        q, y = jnp.asarray(q), jnp.asarray(y)
        if q.ndim != 2 or y.ndim != 2:
            raise ValueError(f"from_samples expects q (n, nq) and y (n, ny), got {q.shape} and {y.shape}")
        mem = cls.create(q.shape[0] if capacity is None else capacity, q.shape[1], y.shape[1])
        return mem.add(q, y)

    @property
    def npts(self) -> int:
        return self.ny // 2

    def replace(self, **kw) -> "Memory":
        return dataclasses.replace(self, **kw)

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


def knn(
    memory: Memory,
    q: jax.Array,
    k: int,
    radius: float | jax.Array = jnp.inf,
    exclude: jax.Array | None = None,
    chunk: int = 4096,
) -> Neighbors:
    """Batched, radius-limited k-nearest neighbours in joint space by chunked brute force.

    Written for a batch (a brute-force scan is a dense ``(B, chunk)`` distance block):
    memory rows are scanned ``chunk`` at a time and merged into a running top-``k``.

    Args:
      memory:  the sample store
      q:       query joint angles, rad                                  (B, nq)
      k:       neighbours per query (static), at most ``memory.capacity``
      radius:  largest joint-space distance of a neighbour, rad
      exclude: a memory row to skip per query (e.g. the query's own), -1 for none (B,)
      chunk:   memory rows per scan step (static)

    Returns:
      ``Neighbors``.
    """
    q = jnp.asarray(q, memory.q.dtype)
    if q.ndim != 2 or q.shape[1] != memory.nq:
        raise ValueError(f"knn expects q of shape (B, {memory.nq}), got {q.shape}")
    if not 1 <= k <= memory.capacity:
        raise ValueError(f"knn needs 1 <= k <= memory capacity ({memory.capacity}), got k={k}")
    B = q.shape[0]
    exclude = jnp.full((B,), -1, jnp.int32) if exclude is None else jnp.asarray(exclude, jnp.int32)
    if exclude.shape != (B,):
        raise ValueError(f"knn expects exclude of shape ({B},), got {exclude.shape}")
    chunk = int(min(chunk, memory.capacity))
    nchunks = -(-memory.capacity // chunk)
    pad = nchunks * chunk - memory.capacity
    mq = jnp.pad(memory.q, ((0, pad), (0, 0))).reshape(nchunks, chunk, memory.nq)
    mv = jnp.pad(memory.valid, (0, pad)).reshape(nchunks, chunk)

    def scan_chunk(best, inp):
        best_d, best_i = best
        c, cq, cv = inp
        rows = c * chunk + jnp.arange(chunk, dtype=jnp.int32)
        d2 = jnp.sum((q[:, None, :] - cq[None]) ** 2, axis=-1)  # (B, chunk)
        d2 = jnp.where(cv[None] & (rows[None] != exclude[:, None]), d2, jnp.inf)
        cand_d = jnp.concatenate([best_d, d2], axis=1)
        cand_i = jnp.concatenate([best_i, jnp.broadcast_to(rows, (B, chunk))], axis=1)
        neg, pos = jax.lax.top_k(-cand_d, k)
        return (-neg, jnp.take_along_axis(cand_i, pos, axis=1)), None

    init = (jnp.full((B, k), jnp.inf, q.dtype), jnp.full((B, k), -1, jnp.int32))
    (d2, idx), _ = jax.lax.scan(scan_chunk, init, (jnp.arange(nchunks), mq, mv))
    radius = jnp.asarray(radius, q.dtype)
    mask = jnp.isfinite(d2) & (d2 <= radius**2)
    idx = jnp.where(mask, idx, -1)
    dist = jnp.where(mask, jnp.sqrt(jnp.where(mask, d2, 0.0)), jnp.inf)
    yk = memory.y[jnp.maximum(idx, 0)].reshape(B, k, memory.npts, 2)
    point_count = jnp.sum(mask[..., None] & jnp.all(jnp.isfinite(yk), axis=-1), axis=1)
    return Neighbors(idx, dist, mask, point_count.astype(jnp.int32))


def knn_reference(q_mem: np.ndarray, valid: np.ndarray, q: np.ndarray, k: int, radius: float = np.inf):
    """Plain NumPy kNN (indices (B, k), -1 beyond the radius); for tests and small memories."""
    d = np.linalg.norm(q[:, None, :] - q_mem[None], axis=-1)
    d[:, ~valid] = np.inf
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    dk = np.take_along_axis(d, idx, axis=1)
    return np.where(dk <= radius, idx, -1), dk


__all__ = ["Memory", "Neighbors", "knn", "knn_reference"]
