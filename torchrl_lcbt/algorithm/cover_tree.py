"""The action cover trees of LCBT: one binary tree over the action box per step.

docs/algorithm.md, "Cover trees": node ``(D, I)`` has depth ``D >= 0`` and index ``I in 1..2^D``; its
children ``(D+1, 2I-1)`` and ``(D+1, 2I)`` split its box at the midpoint along axis ``D mod d``. Every
tree starts with the root and its two children. This module is pure torch (no TorchRL import).

Nodes are identified by an integer id per tree, assigned in creation order: the root is ``0``, the
children of a node are two consecutive ids ``left, left + 1``. Parents therefore always have smaller ids
than their children, which the bound computation relies on.
"""

from __future__ import annotations

import numpy as np
import torch

from torchrl_lcbt.algorithm.state_checks import check_trees

__all__ = ["CoverTrees"]


class _GrowableTree:
    """Node arrays of one tree, grown by doubling so that expansion is amortised O(1)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor, capacity: int = 64) -> None:
        dim = low.shape[0]
        self.size = 1
        self.depth = torch.zeros(capacity, dtype=torch.long)
        self.index = torch.ones(capacity, dtype=torch.long)
        self.left = torch.full((capacity,), -1, dtype=torch.long)
        self.box_low = torch.empty(capacity, dim, dtype=low.dtype)
        self.box_high = torch.empty(capacity, dim, dtype=low.dtype)
        self.box_low[0] = low
        self.box_high[0] = high
        self.max_depth = 0
        self._levels: list[torch.Tensor] | None = None
        # Python mirrors of the structure for the scalar (one cell at a time) code path.
        self.py_left = [-1]
        self.py_depth = [0]
        self.py_parent = [-1]
        self.py_low = [low.tolist()]
        self.py_high = [high.tolist()]
        self.py_center = [[(a + b) / 2 for a, b in zip(self.py_low[0], self.py_high[0])]]
        self.np_center = np.empty((capacity, dim), dtype=np.float64)
        self.np_center[0] = self.py_center[0]
        self.leftmost = 0

    def _grow(self, needed: int) -> None:
        capacity = self.depth.shape[0]
        if needed <= capacity:
            return
        new_capacity = max(needed, 2 * capacity)
        for name, fill in (("depth", 0), ("index", 1), ("left", -1)):
            old = getattr(self, name)
            new = torch.full((new_capacity,), fill, dtype=old.dtype)
            new[:capacity] = old
            setattr(self, name, new)
        for name in ("box_low", "box_high"):
            old = getattr(self, name)
            new = torch.empty(new_capacity, old.shape[1], dtype=old.dtype)
            new[:capacity] = old
            setattr(self, name, new)
        center = np.empty((new_capacity, self.np_center.shape[1]), dtype=np.float64)
        center[:capacity] = self.np_center
        self.np_center = center

    def expand(self, node: int) -> None:
        """Adds the two children of ``node`` (which must be a leaf)."""
        first = self.size
        self._grow(first + 2)
        depth = int(self.depth[node])
        index = int(self.index[node])
        axis = depth % self.box_low.shape[1]
        low, high = self.box_low[node], self.box_high[node]
        middle = (low[axis] + high[axis]) / 2
        for offset in (0, 1):
            child = first + offset
            self.depth[child] = depth + 1
            self.index[child] = 2 * index - 1 + offset
            self.box_low[child] = low
            self.box_high[child] = high
        self.box_high[first, axis] = middle
        self.box_low[first + 1, axis] = middle
        self.left[node] = first
        self.py_left[node] = first
        self.py_left += [-1, -1]
        self.py_depth += [depth + 1, depth + 1]
        self.py_parent += [node, node]
        parent_low, parent_high = self.py_low[node], self.py_high[node]
        left_high, right_low = list(parent_high), list(parent_low)
        left_high[axis] = right_low[axis] = float(middle)
        self.py_low += [parent_low, right_low]
        self.py_high += [left_high, parent_high]
        self.py_center += [
            [(a + b) / 2 for a, b in zip(parent_low, left_high)],
            [(a + b) / 2 for a, b in zip(right_low, parent_high)],
        ]
        self.np_center[first : first + 2] = self.py_center[first : first + 2]
        if node == self.leftmost:
            self.leftmost = first
        self.size = first + 2
        self.max_depth = max(self.max_depth, depth + 1)
        self._levels = None

    def levels(self) -> list[torch.Tensor]:
        """Internal nodes grouped by depth, deepest first (the order in which B is computed)."""
        if self._levels is None:
            left = self.left[: self.size]
            depth = self.depth[: self.size]
            internal = (left >= 0).nonzero().squeeze(-1)
            self._levels = [
                internal[depth[internal] == level] for level in range(self.max_depth - 1, -1, -1)
            ]
        return self._levels


class CoverTrees:
    """The ``horizon`` action cover trees, one per step.

    Args:
        low: lower corner of the action box, shape ``[d]``.
        high: upper corner of the action box, shape ``[d]``.
        horizon: number of trees ``H``.

    Examples:
        >>> import torch
        >>> trees = CoverTrees(torch.tensor([-1.0]), torch.tensor([1.0]), horizon=2)
        >>> trees.num_nodes
        6
        >>> trees.node_index(0).tolist()
        [[0, 1], [1, 1], [1, 2]]
        >>> trees.center(0, torch.tensor([1, 2])).tolist()
        [[-0.5], [0.5]]
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor, horizon: int) -> None:
        self.low = low
        self.high = high
        self.horizon = horizon
        self._trees = [_GrowableTree(low, high) for _ in range(horizon)]
        for tree in self._trees:
            tree.expand(0)  # Algorithm 1, line 1: every tree starts with the root and its children.
        self.num_nodes = 3 * horizon

    def size(self, step: int) -> int:
        return self._trees[step].size

    @property
    def sizes(self) -> list[int]:
        """The node count of every tree, in step order."""
        return [tree.size for tree in self._trees]

    def is_leaf(self, step: int, node: int) -> bool:
        return self._trees[step].py_left[node] < 0

    def depth_of(self, step: int, node: int) -> int:
        return self._trees[step].py_depth[node]

    def expand(self, step: int, node: int) -> None:
        self._trees[step].expand(node)
        self.num_nodes += 2

    def depth(self, step: int) -> torch.Tensor:
        tree = self._trees[step]
        return tree.depth[: tree.size]

    def left(self, step: int) -> torch.Tensor:
        tree = self._trees[step]
        return tree.left[: tree.size]

    def max_depth(self, step: int) -> int:
        return self._trees[step].max_depth

    def levels(self, step: int) -> list[torch.Tensor]:
        return self._trees[step].levels()

    def py_boxes(self, step: int, node: int) -> tuple[list[float], list[float]]:
        """The box of one node as Python lists ``(low, high)``."""
        tree = self._trees[step]
        return tree.py_low[node], tree.py_high[node]

    def leftmost(self, step: int) -> int:
        """The leaf reached by always going left (the walk when every bound is ``-inf``)."""
        return self._trees[step].leftmost

    def py_centers(self, step: int) -> list[list[float]]:
        """The centre of every node's box, as Python lists (float64 arithmetic)."""
        return self._trees[step].py_center

    def np_centers(self, step: int) -> np.ndarray:
        """The same centres as a float64 array ``[size, d]`` (a view, not to be written)."""
        tree = self._trees[step]
        return tree.np_center[: tree.size]

    def structure(self, step: int) -> tuple[list[int], list[int], list[int]]:
        """``(left, depth, parent)`` of tree ``step`` as Python lists (left child id or -1)."""
        tree = self._trees[step]
        return tree.py_left, tree.py_depth, tree.py_parent

    def node_index(self, step: int) -> torch.Tensor:
        """``(D, I)`` of every node of tree ``step``, in node-id order, shape ``[N, 2]``."""
        tree = self._trees[step]
        return torch.stack([tree.depth[: tree.size], tree.index[: tree.size]], dim=-1)

    def boxes(self, step: int, node: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        tree = self._trees[step]
        return tree.box_low[node], tree.box_high[node]

    def center(self, step: int, node: torch.Tensor) -> torch.Tensor:
        low, high = self.boxes(step, node)
        return (low + high) / 2

    def state_dict(self) -> dict[str, torch.Tensor]:
        sizes = torch.tensor([tree.size for tree in self._trees], dtype=torch.long)
        return {
            "tree_sizes": sizes,
            "tree_depth": torch.cat([tree.depth[: tree.size] for tree in self._trees]),
            "tree_index": torch.cat([tree.index[: tree.size] for tree in self._trees]),
            "tree_left": torch.cat([tree.left[: tree.size] for tree in self._trees]),
            "tree_box_low": torch.cat([tree.box_low[: tree.size] for tree in self._trees]),
            "tree_box_high": torch.cat([tree.box_high[: tree.size] for tree in self._trees]),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Replaces the trees by ``state``'s, once it is checked to be ``horizon`` cover trees.

        A refused state (``ValueError`` naming the entry, see
        :func:`~torchrl_lcbt.algorithm.state_checks.check_trees`) changes nothing.
        """
        self._install(check_trees(state, self.horizon, self.low, self.high))

    def _install(self, state: dict[str, torch.Tensor]) -> None:
        """Replaces the trees by those of a checked state (``check_trees``)."""
        sizes = state["tree_sizes"].tolist()
        trees = []
        start = 0
        for size in sizes:
            tree = _GrowableTree(self.low, self.high, capacity=max(64, size))
            stop = start + size
            tree.depth[:size] = state["tree_depth"][start:stop]
            tree.index[:size] = state["tree_index"][start:stop]
            tree.left[:size] = state["tree_left"][start:stop]
            tree.box_low[:size] = state["tree_box_low"][start:stop].to(self.low.dtype)
            tree.box_high[:size] = state["tree_box_high"][start:stop].to(self.low.dtype)
            tree.size = size
            tree.max_depth = int(tree.depth[:size].max())
            tree.py_left = tree.left[:size].tolist()
            tree.py_depth = tree.depth[:size].tolist()
            tree.py_parent = [-1] * size
            tree.py_low = tree.box_low[:size].tolist()
            tree.py_high = tree.box_high[:size].tolist()
            tree.py_center = [
                [(a + b) / 2 for a, b in zip(low, high)]
                for low, high in zip(tree.py_low, tree.py_high)
            ]
            tree.np_center[:size] = tree.py_center
            leftmost = 0
            while tree.py_left[leftmost] >= 0:
                leftmost = tree.py_left[leftmost]
            tree.leftmost = leftmost
            for parent, child in enumerate(tree.py_left):
                if child >= 0:
                    tree.py_parent[child] = tree.py_parent[child + 1] = parent
            trees.append(tree)
            start = stop
        self._trees = trees
        self.num_nodes = sum(sizes)
