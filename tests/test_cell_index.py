"""The memory's exact grid index (``vmrrt.model_free.cell_index``): the neighbours ``knn`` finds through
it are the brute force's, on random, clustered and duplicated memories, with empty cells and queries
outside the data, and it answers most queries of an even memory itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vmrrt.model_free import cell_index
from vmrrt.model_free.memory import INDEX_CAPACITY, Memory, knn, knn_reference

NQ, NY, N, B = 4, 8, 40_000, 256


def _memories():
    rng = np.random.default_rng(0)
    even = rng.uniform(-2, 2, (N, NQ))
    centres = rng.normal(size=(20, NQ)) * 1.5
    clustered = centres[rng.integers(0, 20, N)] + 0.05 * rng.normal(size=(N, NQ))
    duplicated = np.repeat(rng.uniform(-1, 1, (N // 50, NQ)), 50, axis=0)
    holes = rng.uniform(-2, 2, (3 * N, NQ))
    holes = holes[np.abs(holes[:, 0]) > 1][:N]  # a slab of empty cells through the middle
    near = lambda m, s: m[rng.integers(0, len(m), B)] + s * rng.normal(size=(B, NQ))  # noqa: E731
    return {
        "even": (even, rng.uniform(-2, 2, (B, NQ)), 32, np.inf),
        "clustered": (clustered, near(clustered, 0.01), 32, np.inf),
        "duplicated": (duplicated, rng.uniform(-1, 1, (B, NQ)), 16, np.inf),
        "empty cells": (holes, rng.uniform(-2, 2, (B, NQ)), 32, np.inf),
        "outside": (even[: N // 2] * 0.5, rng.uniform(-5, 5, (B, NQ)), 8, np.inf),
        "radius": (even, rng.uniform(-2, 2, (B, NQ)), 32, 0.3),
    }


@pytest.mark.parametrize("name", list(_memories()))
def test_index_neighbours_are_the_brute_force_ones(name):
    qm, qq, k, radius = _memories()[name]
    qm, qq = qm.astype(np.float32), qq.astype(np.float32)
    mem = Memory.from_samples(qm, np.zeros((len(qm), NY), np.float32), capacity=max(len(qm), INDEX_CAPACITY))
    assert mem.index is not None  # a large memory carries its index, and knn reads it by default
    exclude = np.where(np.arange(B) % 3 == 0, np.arange(B), -1).astype(np.int32)
    nb = jax.jit(lambda m, x, e: knn(m, x, k, radius, e))(mem, jnp.asarray(qq), jnp.asarray(exclude))
    brute = jax.jit(lambda m, x, e: knn(m, x, k, radius, e))(mem.replace(index=None), jnp.asarray(qq), jnp.asarray(exclude))
    valid = np.asarray(mem.valid)
    ref_idx, ref_d = [], []
    for i in range(B):  # the reference with the excluded row taken out
        v = valid.copy()
        if exclude[i] >= 0:
            v[exclude[i]] = False
        a, d = knn_reference(np.asarray(mem.q), v, qq[i:i + 1], k, radius)
        ref_idx.append(a[0]), ref_d.append(np.where(d[0] <= radius, d[0], np.inf))
    ref_idx, ref_d = np.array(ref_idx), np.array(ref_d)
    np.testing.assert_allclose(np.asarray(nb.dist), ref_d, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(nb.mask), np.isfinite(ref_d))
    # the same rows, where no other row ties the k-th distance (then any of the tied rows is right)
    idx, bidx = np.asarray(nb.idx), np.asarray(brute.idx)
    d_all = np.linalg.norm(np.asarray(mem.q)[None] - qq[:, None], axis=-1)
    for i in range(B):
        kth = ref_d[i][np.isfinite(ref_d[i])]
        tie = kth.size and np.sum(np.abs(d_all[i][valid] - kth[-1]) <= 1e-6) > 1
        if not tie:
            assert set(idx[i][idx[i] >= 0]) == set(ref_idx[i][ref_idx[i] >= 0]) == set(bidx[i][bidx[i] >= 0]), (name, i)


def test_index_answers_an_even_memory_itself_and_follows_add():
    rng = np.random.default_rng(1)
    qm = rng.uniform(-2, 2, (N, NQ)).astype(np.float32)
    mem = Memory.create(INDEX_CAPACITY * 2, NQ, NY).add(qm, np.zeros((N, NY), np.float32))
    qq = jnp.asarray(rng.uniform(-2, 2, (B, NQ)).astype(np.float32))
    _, _, exact = cell_index.search(mem.index, mem.q, mem.valid, qq, 32, jnp.inf, jnp.full(B, -1))
    assert float(jnp.mean(exact)) > 0.9  # the index does the work; the brute force is its fallback
    far = np.array([[3.0, 3.0, 3.0, 3.0]], np.float32)  # outside the indexed box
    grown = mem.add(far, np.zeros((1, NY), np.float32))
    nb = knn(grown, jnp.asarray(far + 0.01), 1)
    assert int(nb.idx[0, 0]) == N  # the new row, found through the rebuilt index
    under_jit = jax.jit(lambda m, a, b: m.add(a, b))(mem, far, np.zeros((1, NY), np.float32))
    assert int(knn(under_jit, jnp.asarray(far + 0.01), 1).idx[0, 0]) == N
    moved = mem.replace(q=mem.q.at[7].set(far[0]))  # new joint angles: the index follows, no stale answer
    assert int(knn(moved, jnp.asarray(far + 0.01), 1).idx[0, 0]) == 7


def test_small_memories_stay_brute_force():
    assert Memory.create(INDEX_CAPACITY - 1, NQ, NY).index is None
    assert Memory.create(INDEX_CAPACITY, NQ, NY).index is not None
