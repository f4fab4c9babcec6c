"""Memory: fixed shapes on append, overflow, pytree behaviour; kNN against a NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vmrrt.model_free.compile_clock import compile_count
from vmrrt.model_free.memory import Memory, knn, knn_reference

NQ, NY = 4, 6


def filled(n=300, capacity=500, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1, 1, (n, NQ)).astype(np.float32)
    y = rng.normal(size=(n, NY)).astype(np.float32)
    y[::4, 2:4] = np.nan  # point 1 missing in every 4th sample
    return Memory.create(capacity, NQ, NY).add(q, y), q, y


def test_create_and_add_keep_shapes_and_values():
    mem = Memory.create(10, NQ, NY)
    assert mem.q.shape == (10, NQ) and mem.y.shape == (10, NY) and int(mem.count) == 0
    assert not np.any(mem.valid) and np.all(np.isnan(mem.y))
    q = np.arange(12, dtype=np.float32).reshape(3, NQ)
    y = np.ones((3, NY), np.float32)
    y[1, :2] = np.nan
    mem2 = mem.add(q, y).add(q[0], y[0])  # a single sample may be given unbatched
    assert mem2.q.shape == mem.q.shape and mem2.y.shape == mem.y.shape
    assert int(mem2.count) == 4
    np.testing.assert_array_equal(mem2.q[:3], q)
    np.testing.assert_array_equal(mem2.q[3], q[0])
    assert np.isnan(mem2.y[1, 0]) and np.isnan(mem2.y[1, 1])  # NaN readings are kept
    np.testing.assert_array_equal(mem2.valid, [True] * 4 + [False] * 6)
    assert int(mem.count) == 0  # frozen: the old memory is unchanged


def test_rows_with_nonfinite_q_are_not_valid():
    q = np.zeros((2, NQ), np.float32)
    q[1, 0] = np.nan
    mem = Memory.create(4, NQ, NY).add(q, np.zeros((2, NY)))
    np.testing.assert_array_equal(mem.valid, [True, False, False, False])


def test_bad_input_and_overflow_raise():
    mem = Memory.create(5, NQ, NY)
    with pytest.raises(ValueError, match="overflow"):
        mem.add(np.zeros((6, NQ)), np.zeros((6, NY)))
    with pytest.raises(ValueError, match="memory.add expects"):
        mem.add(np.zeros((2, NQ + 1)), np.zeros((2, NY)))
    with pytest.raises(ValueError, match="memory.add expects"):
        mem.add(np.zeros((2, NQ)), np.zeros((3, NY)))
    with pytest.raises(ValueError, match="capacity"):
        Memory.create(0, NQ, NY)
    with pytest.raises(ValueError, match="even ny"):
        Memory.create(5, NQ, 5)
    with pytest.raises(ValueError, match="k <= memory capacity"):
        knn(mem, np.zeros((1, NQ)), 6)
    with pytest.raises(ValueError, match="knn expects q"):
        knn(mem, np.zeros((1, NQ + 1)), 2)


def test_add_under_jit_drops_overflow_and_does_not_recompile():
    mem = Memory.create(5, NQ, NY)
    add = jax.jit(lambda m, q, y: m.add(q, y))
    ones = jnp.ones((2, NQ)), jnp.ones((2, NY))
    mem = add(mem, *ones)
    before = compile_count()
    for _ in range(3):
        mem = add(mem, *ones)
    assert compile_count() == before  # same shapes every time: one compilation
    assert int(mem.count) == 5 and bool(np.all(mem.valid))


def test_memory_is_a_pytree_with_static_sizes():
    mem, _, _ = filled()
    leaves, treedef = jax.tree_util.tree_flatten(mem)
    assert len(leaves) == 4
    back = jax.tree_util.tree_unflatten(treedef, leaves)
    assert (back.capacity, back.nq, back.ny) == (500, NQ, NY)


@pytest.mark.parametrize("chunk", [64, 128, 4096])
def test_knn_matches_reference(chunk):
    mem, q, y = filled()
    rng = np.random.default_rng(1)
    queries = rng.uniform(-1, 1, (17, NQ)).astype(np.float32)
    nb = knn(mem, queries, 8, chunk=chunk)
    idx, dist = knn_reference(q, np.ones(len(q), bool), queries, 8)
    np.testing.assert_array_equal(nb.idx, idx)
    np.testing.assert_allclose(nb.dist, dist, rtol=1e-5, atol=1e-6)
    assert np.all(nb.mask)
    counts = np.array([[np.isfinite(y[i, 2 * p : 2 * p + 2]).all(axis=-1).sum() for p in range(NY // 2)] for i in idx])
    np.testing.assert_array_equal(nb.point_count, counts)


def test_knn_radius_exclude_and_sparse_memory():
    mem, q, _ = filled(n=20, capacity=50)
    queries = q[:3] + 1e-3
    nb = knn(mem, queries, 10, radius=0.5, exclude=jnp.array([0, -1, 2]))
    idx, dist = knn_reference(q, np.ones(20, bool), queries, 11, radius=0.5)
    for b, ex in enumerate([0, -1, 2]):
        want = [i for i in idx[b] if i != ex and i >= 0][:10]
        got = [i for i in np.asarray(nb.idx[b]) if i >= 0]
        assert got == want
    assert np.all(np.asarray(nb.dist)[~np.asarray(nb.mask)] == np.inf)
    assert np.all(np.asarray(nb.idx)[~np.asarray(nb.mask)] == -1)
    assert np.all(np.asarray(nb.dist)[np.asarray(nb.mask)] <= 0.5)
    empty = knn(Memory.create(50, NQ, NY), queries, 10)
    assert not np.any(empty.mask) and np.all(empty.point_count == 0)
