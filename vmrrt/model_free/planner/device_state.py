"""The round kernel's device-resident state: the memory, its free flags and both trees' search views.

The host's numpy buffers (the memory rows in ``solve``, the ``Tree`` buffers) stay the reference.
Each round hands the kernel only what changed since the last one, in fixed shapes so that it
compiles once: the rows measured by the last exploration (at most ``R``) and the nodes added to
either tree (at most ``U``). The kernel writes them in (``apply_updates``) and returns the state,
donated, so nothing of the memory or the trees crosses to the device again; a cut (rare) sends the
trees' search views whole. The kernel's result tree travels back as one flat array per dtype
(``ResultLayout``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def apply_updates(state: dict, upd: dict) -> dict:
    """``state`` with the host's news written in (see ``DeviceState.updates``); idle entries write nowhere."""
    cap = state["mq"].shape[0]
    i = jnp.arange(upd["rows_q"].shape[0], dtype=jnp.int32)
    rows = jnp.where(i < upd["rows_n"], upd["rows_lo"] + i, cap)
    at = upd["node_at"]  # tree * tree_capacity + node; 2 * tree_capacity for an idle entry

    def nodes(buf, v):
        flat = buf.reshape((buf.shape[0] * buf.shape[1],) + buf.shape[2:])
        return flat.at[at].set(v, mode="drop").reshape(buf.shape)

    return dict(state, mq=state["mq"].at[rows].set(upd["rows_q"], mode="drop"),
                my=state["my"].at[rows].set(upd["rows_y"], mode="drop"),
                mv=state["mv"].at[rows].set(upd["rows_v"], mode="drop"),
                tq=nodes(state["tq"], upd["node_q"]), ty=nodes(state["ty"], upd["node_y"]),
                tJ=nodes(state["tJ"], upd["node_J"]))


class DeviceState:
    """The device copy of the memory and trees, and the news it still lacks.

    Args:
      mq, my, mv: the host memory buffers (capacity, nq), (capacity, ny), (capacity,); rows up to
                  ``count`` filled
      free:       the rows' free flags (capacity,)
      trees:      the two ``Tree`` s (their ``n`` nodes are sent now)
      rows:       R, memory rows per round at most (one exploration)
      nodes:      U, tree nodes added per round at most
    """

    def __init__(self, mq, my, mv, free, trees, count: int, rows: int, nodes: int):
        self.trees, self.R, self.U = trees, int(rows), int(nodes)
        self._mq, self._my, self._mv = mq, my, mv
        self.rows_lo, self.rows_n = int(count), 0
        # copies: a donated device buffer must never alias the host's numpy memory
        self.state = jax.device_put(dict(mq=mq.copy(), my=my.copy(), mv=mv.copy(), free=free.copy(), **self._views()))
        self.sent = [t.n for t in trees]

    def _views(self) -> dict:
        views = [t.search_view() for t in self.trees]
        return dict(tq=np.stack([v[0] for v in views]), ty=np.stack([v[1] for v in views]),
                    tJ=np.stack([t.J for t in self.trees]))

    def rows_added(self, lo: int, n: int):
        """The host wrote memory rows ``lo`` .. ``lo + n`` (one exploration, after the round)."""
        if self.rows_n and lo != self.rows_lo + self.rows_n:
            raise AssertionError("memory rows must be sent in order")
        if self.rows_n + n > self.R:
            raise ValueError(f"{self.rows_n + n} memory rows in one round, more than the kernel's {self.R}")
        self.rows_lo, self.rows_n = (lo, n) if not self.rows_n else (self.rows_lo, self.rows_n + n)

    def resend_trees(self):
        """After a cut: the trees' search views travel whole (before the next round)."""
        self.state = dict(self.state, **jax.device_put(self._views()))
        self.sent = [t.n for t in self.trees]

    def updates(self) -> dict:
        """The news for this round's kernel, fixed shapes (numpy); marks it sent."""
        nq, ny = self._mq.shape[1], self._my.shape[1]
        rows_q = np.zeros((self.R, nq), np.float32)
        rows_y = np.full((self.R, ny), np.nan, np.float32)
        lo, n = self.rows_lo, self.rows_n
        rows_v = np.zeros(self.R, bool)
        rows_q[:n], rows_y[:n], rows_v[:n] = self._mq[lo:lo + n], self._my[lo:lo + n], self._mv[lo:lo + n]
        cap = self.trees[0].capacity
        new = [(w, i) for w, t in enumerate(self.trees) for i in range(self.sent[w], t.n)]
        if len(new) > self.U:
            self.resend_trees()
            new = []
        at = np.full(self.U, 2 * cap, np.int32)
        node_q = np.zeros((self.U, nq), np.float32)
        node_y = np.zeros((self.U, ny), np.float32)
        node_J = np.zeros((self.U, ny, nq), np.float32)
        for j, (w, i) in enumerate(new):
            t = self.trees[w]
            at[j], node_q[j], node_y[j], node_J[j] = w * cap + i, t.q[i], t.y[i], t.J[i]
        self.sent = [t.n for t in self.trees]
        self.rows_lo, self.rows_n = lo + n, 0
        return dict(rows_q=rows_q, rows_y=rows_y, rows_v=rows_v, rows_lo=np.int32(lo), rows_n=np.int32(n), node_at=at,
                    node_q=node_q, node_y=node_y, node_J=node_J)


class ResultLayout:
    """Packs the kernel's result tree into one flat array per dtype (one transfer each), unpacks on the host.

    ``pack`` runs at trace time and records the tree structure and the leaves' shapes; ``unpack``
    gives numpy views of the fetched buffers in the same tree.
    """

    def __init__(self):
        self.treedef, self.leaves = None, []

    def pack(self, tree) -> dict:
        leaves, self.treedef = jax.tree.flatten(tree)
        bufs: dict[str, list] = {}
        self.leaves = []
        for a in leaves:
            name = jnp.dtype(a.dtype).name
            self.leaves.append((name, sum(b.size for b in bufs.get(name, [])), a.shape))
            bufs.setdefault(name, []).append(a.reshape(-1))
        return {n: jnp.concatenate(v) for n, v in bufs.items()}

    def unpack(self, bufs: dict):
        leaves = [bufs[n][off:off + int(np.prod(shape))].reshape(shape) for n, off, shape in self.leaves]
        return jax.tree.unflatten(self.treedef, leaves)


__all__ = ["DeviceState", "ResultLayout", "apply_updates"]
