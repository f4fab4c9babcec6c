"""The round kernel's device state stays equal to the host's memory and trees, update after update."""

import jax
import numpy as np

from vmrrt.model_free.planner.device_state import DeviceState, ResultLayout, apply_updates
from vmrrt.model_free.planner.tree import Tree

CAP, TCAP, NQ, NY, NS = 64, 16, 4, 12, 8
_apply = jax.jit(apply_updates)


def _host(rng, count):
    mq = np.zeros((CAP, NQ), np.float32)
    my = np.full((CAP, NY), np.nan, np.float32)
    mv = np.zeros(CAP, bool)
    mq[:count], my[:count], mv[:count] = rng.normal(size=(count, NQ)), rng.normal(size=(count, NY)), True
    return mq, my, mv


def _add_node(rng, tree, row):
    parent = int(rng.integers(tree.n)) if tree.n else -1
    return tree.add(row, rng.normal(size=NQ), rng.normal(size=NY), rng.normal(size=(NY, NQ)), True, parent)


def _expect(dev, mq, my, mv, free, trees):
    st = jax.device_get(dev.state)
    np.testing.assert_array_equal(st["mq"], mq)
    np.testing.assert_array_equal(st["my"], my)
    np.testing.assert_array_equal(st["mv"], mv)
    np.testing.assert_array_equal(st["free"], free)
    for w, t in enumerate(trees):
        q, y = t.search_view()
        n = t.n  # rows past n are never read (the kernel searches the first n)
        np.testing.assert_array_equal(st["tq"][w, :n], q[:n])
        np.testing.assert_array_equal(st["ty"][w, :n], y[:n])
        np.testing.assert_array_equal(st["tJ"][w, :n], t.J[:n])


def test_updates_keep_the_device_state_equal_to_the_host():
    rng = np.random.default_rng(0)
    count = 20
    mq, my, mv = _host(rng, count)
    free = rng.random(CAP) < 0.5
    trees = [Tree(TCAP, NQ, NY, NS) for _ in range(2)]
    for w in range(2):
        _add_node(rng, trees[w], -1 - w)
    dev = DeviceState(mq, my, mv, free, trees, count, rows=9, nodes=4)
    row = 0
    for r in range(6):
        upd = dev.updates()
        dev.state = _apply(dev.state, upd)
        _expect(dev, mq, my, mv, free, trees)
        for _ in range(int(rng.integers(0, 4))):  # nodes (some rows repeat: the tree keeps its node)
            _add_node(rng, trees[int(rng.integers(2))], row % 7)
            row += 1
        if r == 2:  # more nodes than one round's update holds: the trees travel whole
            for _ in range(5):
                _add_node(rng, trees[0], 100 + row)
                row += 1
        if r == 3:
            trees[1].cut(1) if trees[1].n > 1 else None
            dev.resend_trees()
        n = int(rng.integers(1, 10))  # an exploration's rows, one with NaN joint angles
        mq[count:count + n], my[count:count + n] = rng.normal(size=(n, NQ)), rng.normal(size=(n, NY))
        my[count, :2] = np.nan
        mv[count:count + n] = np.all(np.isfinite(mq[count:count + n]), 1)
        dev.rows_added(count, n)
        count += n
    dev.state = _apply(dev.state, dev.updates())
    _expect(dev, mq, my, mv, free, trees)


def test_too_many_rows_in_one_round_are_refused():
    rng = np.random.default_rng(1)
    mq, my, mv = _host(rng, 5)
    trees = [Tree(TCAP, NQ, NY, NS) for _ in range(2)]
    dev = DeviceState(mq, my, mv, np.zeros(CAP, bool), trees, 5, rows=9, nodes=4)
    dev.rows_added(5, 6)
    try:
        dev.rows_added(11, 4)
    except ValueError as e:
        assert "10 memory rows in one round" in str(e)
    else:
        raise AssertionError("10 rows for a kernel of 9 were accepted")


def test_result_layout_round_trips_a_tree_of_mixed_dtypes():
    tree = dict(a=np.arange(6, dtype=np.float32).reshape(2, 3), b=dict(c=np.array([True, False]), d=np.int32([[4], [5]])),
                e=np.float32([7.5]))
    lay = ResultLayout()
    packed = jax.jit(lambda t: lay.pack(t))(tree)
    assert sorted(packed) == ["bool", "float32", "int32"]
    out = lay.unpack(jax.device_get(packed))
    for x, y in zip(jax.tree.leaves(tree), jax.tree.leaves(out)):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)
