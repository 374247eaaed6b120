"""Sparse per-(step, node, cell) statistics ``T`` and ``Q_hat`` of LCBT.

docs/algorithm.md, "Statistics": counts and running means are kept per cell, as in the paper's definition
of ``T^h_(D,I)(k)``. A dense ``[num_cells, num_nodes]`` table would not fit Env 3 (``M = 59049``), so
only the pairs actually visited are stored: per tree, compact arrays (8 bytes a value) indexed by a
slot, a hash map from ``(cell, node)`` to the slot, and each cell's list of slots so that the entries
of a cell are found without scanning the others.
"""

from __future__ import annotations

from array import array

import numpy as np
import torch

from torchrl_lcbt.algorithm.state_checks import check_statistics

__all__ = ["SparseStatistics"]

_NODE_BITS = 32
_NO_SLOTS: list[int] = []


class _TreeStatistics:
    def __init__(self) -> None:
        self.slot: dict[int, int] = {}
        self.by_cell: dict[int, list[int]] = {}
        self.cell = array("q")
        self.node = array("q")
        self.count = array("q")
        self.mean = array("d")

    def add(self, cell: int, node: int, count: int, mean: float) -> None:
        slot = len(self.node)
        self.slot[(cell << _NODE_BITS) | node] = slot
        self.by_cell.setdefault(cell, []).append(slot)
        self.cell.append(cell)
        self.node.append(node)
        self.count.append(count)
        self.mean.append(mean)


class SparseStatistics:
    """Visit counts and mean returns per (step, node, cell), stored only where visited.

    Examples:
        >>> import torch
        >>> stats = SparseStatistics(horizon=2)
        >>> stats.get(0, cell=3, node=1)
        (0, 0.0)
        >>> stats.set(0, cell=3, node=1, count=2, mean=0.5)
        >>> stats.get(0, cell=3, node=1)
        (2, 0.5)
        >>> stats.cell_entries(0, 3)
        {1: (2, 0.5)}
        >>> row, node, count, mean = stats.rows(0, torch.tensor([5, 3]))
        >>> row.tolist(), node.tolist(), count.tolist(), mean.tolist()
        ([1], [1], [2], [0.5])
    """

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self._trees = [_TreeStatistics() for _ in range(horizon)]

    def __len__(self) -> int:
        return sum(len(tree.node) for tree in self._trees)

    def get(self, step: int, cell: int, node: int) -> tuple[int, float]:
        tree = self._trees[step]
        slot = tree.slot.get((cell << _NODE_BITS) | node)
        if slot is None:
            return 0, 0.0
        return tree.count[slot], tree.mean[slot]

    def set(self, step: int, cell: int, node: int, count: int, mean: float) -> None:
        tree = self._trees[step]
        slot = tree.slot.get((cell << _NODE_BITS) | node)
        if slot is None:
            tree.add(cell, node, count, mean)
        else:
            tree.count[slot] = count
            tree.mean[slot] = mean

    def increment(self, step: int, cell: int, node: int, value: float) -> tuple[int, float]:
        """``T += 1``; ``Q_hat <- (1 - 1/T) Q_hat + value / T`` (docs/algorithm.md, "Update"); returns both."""
        tree = self._trees[step]
        key = (cell << _NODE_BITS) | node
        slot = tree.slot.get(key)
        if slot is None:
            mean = (1 - 1 / 1) * 0.0 + value / 1
            tree.add(cell, node, 1, mean)
            return 1, mean
        count = tree.count[slot] + 1
        mean = (1 - 1 / count) * tree.mean[slot] + value / count
        tree.count[slot] = count
        tree.mean[slot] = mean
        return count, mean

    def cell_slots(self, step: int, cell: int) -> tuple[list[int], array, array, array]:
        """The slots of tree ``step``'s entries in ``cell`` and the ``node, count, mean`` columns."""
        tree = self._trees[step]
        return tree.by_cell.get(cell, _NO_SLOTS), tree.node, tree.count, tree.mean

    def cell_size(self, step: int, cell: int) -> int:
        """Number of nodes of tree ``step`` with statistics in ``cell``."""
        return len(self._trees[step].by_cell.get(cell, _NO_SLOTS))

    def cell_entries(self, step: int, cell: int) -> dict[int, tuple[int, float]]:
        """``{node: (count, mean)}`` of tree ``step`` in one cell."""
        tree = self._trees[step]
        return {
            tree.node[slot]: (tree.count[slot], tree.mean[slot])
            for slot in tree.by_cell.get(cell, ())
        }

    def rows(
        self, step: int, cells: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every stored entry of tree ``step`` in the given cells.

        Returns ``(row, node, count, mean)``: ``row[j]`` is the position in ``cells`` of entry ``j``.
        """
        tree = self._trees[step]
        rows: list[int] = []
        slots: list[int] = []
        for row, cell in enumerate(cells.tolist()):
            found = tree.by_cell.get(cell, ())
            slots.extend(found)
            rows.extend([row] * len(found))
        if not slots:
            empty = torch.empty(0, dtype=torch.long)
            return empty, empty, empty, torch.empty(0, dtype=torch.float64)
        # Through numpy: torch.tensor on a long Python list costs several times more.
        index = torch.from_numpy(np.array(slots, dtype=np.int64))
        return (
            torch.from_numpy(np.array(rows, dtype=np.int64)),
            torch.frombuffer(tree.node, dtype=torch.long)[index],
            torch.frombuffer(tree.count, dtype=torch.long)[index],
            torch.frombuffer(tree.mean, dtype=torch.float64)[index],
        )

    def nbytes(self) -> int:
        """Bytes of the arrays and of the hash maps (the dominant Python objects, estimated)."""
        total = 0
        for tree in self._trees:
            entries = len(tree.node)
            total += 4 * 8 * entries  # cell, node, count, mean arrays
            total += tree.slot.__sizeof__() + 2 * 32 * entries  # hash map and its int objects
            total += tree.by_cell.__sizeof__() + sum(
                slots.__sizeof__() for slots in tree.by_cell.values()
            )
        return total

    def state_dict(self) -> dict[str, torch.Tensor]:
        def column(name: str, dtype: torch.dtype) -> torch.Tensor:
            parts = [torch.tensor(getattr(tree, name), dtype=dtype) for tree in self._trees]
            return torch.cat(parts)

        return {
            "stats_sizes": torch.tensor([len(t.node) for t in self._trees], dtype=torch.long),
            "stats_cell": column("cell", torch.long),
            "stats_node": column("node", torch.long),
            "stats_count": column("count", torch.long),
            "stats_mean": column("mean", torch.float64),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Replaces the statistics by ``state``'s, once checked (``check_statistics``).

        Alone, the statistics know neither the trees nor ``k``: nodes are checked to be ids (``>= 0``)
        and counts to be ``>= 1``; :meth:`LCBT.load_state_dict` checks them against its trees and
        ``k``. A refused state (``ValueError`` naming the entry) changes nothing.
        """
        self._install(check_statistics(state, self.horizon))

    def _install(self, state: dict[str, torch.Tensor]) -> None:
        """Replaces the statistics by those of a checked state (``check_statistics``)."""
        sizes = state["stats_sizes"].tolist()
        columns = [state[f"stats_{name}"].tolist() for name in ("cell", "node", "count", "mean")]
        trees = []
        start = 0
        for size in sizes:
            tree = _TreeStatistics()
            for cell, node, count, mean in zip(*(c[start : start + size] for c in columns)):
                tree.add(cell, node, count, mean)
            trees.append(tree)
            start += size
        self._trees = trees
