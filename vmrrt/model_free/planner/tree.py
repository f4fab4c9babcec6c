"""A search tree in fixed-capacity numpy buffers: nodes ``(q, y = (s, o), J)``, inlier flag, parent.

Nodes are raw visual-motor data points: each carries the memory row it came from
(``START_ROW`` / ``GOAL_ROW`` for the taught roots), so a data point enters a tree at
most once. The buffers keep their capacity, so the round kernel that reads them compiles
once. A node whose edge failed the path's re-check is cut with its subtree (``Tree.cut``): it
stays in the buffers, is never the nearest node again (``Tree.search_view``) and its data point
never re-enters the tree.
"""

from __future__ import annotations

import numpy as np

START_ROW, GOAL_ROW = -1, -2
CUT_Q = 1.0e3  # joint angles of a cut node in the search view, rad: never the nearest node


class TreeFull(RuntimeError):
    """A tree reached its capacity."""


class Tree:
    """Nodes of one tree (root at index 0).

    Attributes:
      q:       joint angles, rad                                   (capacity, nq)
      y:       readings, target then obstacle points, px          (capacity, ny)
      J:       local Jacobian estimate                            (capacity, ny, nq)
      inlier:  the node's reading was labelled inlier (or is a taught root) (capacity,)
      parent:  parent node, -1 for the root                       (capacity,)
      row:     memory row of the data point, START_ROW / GOAL_ROW for roots (capacity,)
      alive:   the node has not been cut                          (capacity,)
      n:       nodes filled
    """

    def __init__(self, capacity: int, nq: int, ny: int, ns: int):
        self.capacity, self.ns = int(capacity), int(ns)
        self.q = np.zeros((capacity, nq), np.float32)
        self.y = np.zeros((capacity, ny), np.float32)
        self.J = np.zeros((capacity, ny, nq), np.float32)
        self.inlier = np.zeros(capacity, bool)
        self.parent = np.full(capacity, -1, np.int32)
        self.row = np.full(capacity, -3, np.int64)
        self.alive = np.ones(capacity, bool)
        self.n = 0
        self._by_row: dict[int, int] = {}

    @property
    def s(self) -> np.ndarray:
        """Target readings of the filled nodes (n, ns)."""
        return self.y[: self.n, : self.ns]

    @property
    def o(self) -> np.ndarray:
        """Obstacle readings of the filled nodes (n, no)."""
        return self.y[: self.n, self.ns :]

    def add(self, row: int, q, y, J, inlier: bool, parent: int) -> int:
        """Adds a data point (or returns the node already holding ``row``; -1 when that node was cut)."""
        row = int(row)
        if row in self._by_row:
            i = self._by_row[row]
            return i if self.alive[i] else -1
        if self.n >= self.capacity:
            raise TreeFull(f"tree capacity {self.capacity} reached")
        i = self.n
        self.q[i], self.y[i], self.J[i] = q, y, J
        self.inlier[i], self.parent[i], self.row[i] = inlier, parent, row
        self._by_row[row] = i
        self.n += 1
        return i

    def cut(self, i: int) -> int:
        """Cuts node ``i`` (not the root) and its subtree; returns the number of nodes cut."""
        if self.parent[i] < 0:
            raise ValueError("the root cannot be cut")
        dead = np.zeros(self.n, bool)
        dead[i] = True
        for j in range(i + 1, self.n):  # a child comes after its parent
            dead[j] = dead[self.parent[j]]
        self.alive[: self.n] &= ~dead
        return int(dead.sum())

    def search_view(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q, y)`` for the nearest-node search: cut nodes far away in joint space and unread."""
        alive = self.alive[:, None]
        return np.where(alive, self.q, np.float32(CUT_Q)), np.where(alive, self.y, np.float32(np.nan))

    def path(self, i: int) -> list[int]:
        """Node indices from the root to node ``i``."""
        out = []
        while i >= 0:
            out.append(int(i))
            i = int(self.parent[i])
        return out[::-1]

    def export(self) -> dict[str, np.ndarray]:
        """The filled nodes as plain arrays (for plotting): q, y, J, inlier, parent, row, alive."""
        n = self.n
        return dict(q=self.q[:n].copy(), y=self.y[:n].copy(), J=self.J[:n].copy(), inlier=self.inlier[:n].copy(),
                    parent=self.parent[:n].copy(), row=self.row[:n].copy(), alive=self.alive[:n].copy())


__all__ = ["Tree", "TreeFull", "START_ROW", "GOAL_ROW"]
