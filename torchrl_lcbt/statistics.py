"""Sparse per-(step, node, cell) statistics ``T`` and ``Q_hat`` of LCBT.

Spec, section "Statistics": counts and running means are kept per cell, as in the paper's definition
of ``T^h_(D,I)(k)``. A dense ``[num_cells, num_nodes]`` table would not fit Env 3 (``M = 59049``), so
only the pairs actually visited are stored: per tree, a key array sorted by ``(cell, node)`` with the
count and mean beside it. Memory is then proportional to the visited pairs, a cell's entries are one
contiguous slice (``searchsorted``), and a lookup is a binary search.
"""

from __future__ import annotations

import torch

__all__ = ["SparseStatistics"]

_NODE_BITS = 32


def _key(cell: torch.Tensor | int, node: torch.Tensor | int) -> torch.Tensor | int:
    return (cell << _NODE_BITS) | node


class _TreeStatistics:
    def __init__(self) -> None:
        self.keys = torch.empty(0, dtype=torch.long)
        self.count = torch.empty(0, dtype=torch.long)
        self.mean = torch.empty(0, dtype=torch.float64)

    def find(self, key: int) -> tuple[int, bool]:
        position = int(torch.searchsorted(self.keys, torch.tensor(key)))
        found = position < self.keys.shape[0] and int(self.keys[position]) == key
        return position, found

    def set(self, key: int, count: int, mean: float) -> None:
        position, found = self.find(key)
        if found:
            self.count[position] = count
            self.mean[position] = mean
            return
        self.keys = torch.cat([self.keys[:position], torch.tensor([key]), self.keys[position:]])
        self.count = torch.cat(
            [self.count[:position], torch.tensor([count]), self.count[position:]]
        )
        self.mean = torch.cat(
            [
                self.mean[:position],
                torch.tensor([mean], dtype=torch.float64),
                self.mean[position:],
            ]
        )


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
        >>> row, node, count, mean = stats.rows(0, torch.tensor([5, 3]))
        >>> row.tolist(), node.tolist(), count.tolist(), mean.tolist()
        ([1], [1], [2], [0.5])
    """

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self._trees = [_TreeStatistics() for _ in range(horizon)]

    def __len__(self) -> int:
        return sum(tree.keys.shape[0] for tree in self._trees)

    def get(self, step: int, cell: int, node: int) -> tuple[int, float]:
        tree = self._trees[step]
        position, found = tree.find(_key(cell, node))
        if not found:
            return 0, 0.0
        return int(tree.count[position]), float(tree.mean[position])

    def set(self, step: int, cell: int, node: int, count: int, mean: float) -> None:
        self._trees[step].set(_key(cell, node), count, mean)

    def rows(
        self, step: int, cells: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every stored entry of tree ``step`` in the given cells.

        Returns ``(row, node, count, mean)``: ``row[j]`` is the position in ``cells`` of entry ``j``.
        """
        tree = self._trees[step]
        start = torch.searchsorted(tree.keys, cells << _NODE_BITS)
        stop = torch.searchsorted(tree.keys, (cells + 1) << _NODE_BITS)
        lengths = stop - start
        row = torch.repeat_interleave(torch.arange(cells.shape[0]), lengths)
        first = torch.cumsum(lengths, 0) - lengths
        position = (
            torch.arange(row.shape[0]) - first.repeat_interleave(lengths) + start[row]
            if row.numel()
            else row
        )
        node = tree.keys[position] & ((1 << _NODE_BITS) - 1)
        return row, node, tree.count[position], tree.mean[position]

    def nbytes(self) -> int:
        return sum(tree.keys.nbytes + tree.count.nbytes + tree.mean.nbytes for tree in self._trees)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "stats_sizes": torch.tensor([t.keys.shape[0] for t in self._trees], dtype=torch.long),
            "stats_keys": torch.cat([t.keys for t in self._trees]),
            "stats_count": torch.cat([t.count for t in self._trees]),
            "stats_mean": torch.cat([t.mean for t in self._trees]),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        sizes = state["stats_sizes"].tolist()
        if len(sizes) != self.horizon:
            raise ValueError(
                f"state_dict holds statistics for {len(sizes)} steps, expected horizon={self.horizon}"
            )
        trees = []
        start = 0
        for size in sizes:
            tree = _TreeStatistics()
            stop = start + size
            tree.keys = state["stats_keys"][start:stop].clone()
            tree.count = state["stats_count"][start:stop].clone()
            tree.mean = state["stats_mean"][start:stop].to(torch.float64).clone()
            trees.append(tree)
            start = stop
        self._trees = trees
