"""A search tree in fixed-capacity numpy buffers: nodes ``(q, y = (s, o), J)``, inlier flag, parent.

Nodes are raw visual-motor data points: each carries the memory row it came from
(``START_ROW`` / ``GOAL_ROW`` for the taught roots), so a data point enters a tree at
most once. The buffers keep their capacity, so the round kernel that reads them
(``Tree.device``) compiles once.
"""

from __future__ import annotations

import numpy as np

START_ROW, GOAL_ROW = -1, -2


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

    def find(self, row: int) -> int:
        """Node index of a memory row, -1 when the row is not in the tree."""
        return self._by_row.get(int(row), -1)

    def add(self, row: int, q, y, J, inlier: bool, parent: int) -> int:
        """Adds a data point (or returns the node already holding ``row``)."""
        row = int(row)
        if row in self._by_row:
            return self._by_row[row]
        if self.n >= self.capacity:
            raise TreeFull(f"tree capacity {self.capacity} reached")
        i = self.n
        self.q[i], self.y[i], self.J[i] = q, y, J
        self.inlier[i], self.parent[i], self.row[i] = inlier, parent, row
        self._by_row[row] = i
        self.n += 1
        return i

    def path(self, i: int) -> list[int]:
        """Node indices from the root to node ``i``."""
        out = []
        while i >= 0:
            out.append(int(i))
            i = int(self.parent[i])
        return out[::-1]

    def export(self) -> dict[str, np.ndarray]:
        """The filled nodes as plain arrays (for plotting): q, y, J, inlier, parent, row."""
        n = self.n
        return dict(q=self.q[:n].copy(), y=self.y[:n].copy(), J=self.J[:n].copy(), inlier=self.inlier[:n].copy(),
                    parent=self.parent[:n].copy(), row=self.row[:n].copy())


__all__ = ["Tree", "TreeFull", "START_ROW", "GOAL_ROW"]
