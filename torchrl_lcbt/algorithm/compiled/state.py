"""The state of :class:`~torchrl_lcbt.algorithm.compiled.CompiledLCBT` as tensors, and back.

The keys and values of the Python engine's :meth:`~torchrl_lcbt.LCBT.state_dict`, so that a state
moves between the engines (and checkpoints do not depend on which one wrote them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from torchrl_lcbt.algorithm.compiled import kernels

if TYPE_CHECKING:
    from torchrl_lcbt.algorithm.compiled.lcbt import CompiledLCBT

__all__ = ["load_arrays", "statistics_state", "tree_state"]


def tree_state(lcbt: CompiledLCBT) -> dict[str, torch.Tensor]:
    """The trees as the ``tree_*`` tensors of :meth:`LCBT.state_dict` (per tree, in id order)."""
    sizes = lcbt._meta[kernels.SIZE].tolist()

    def column(array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(
            np.concatenate([array[step, :size] for step, size in enumerate(sizes)])
        )

    return {
        "tree_sizes": torch.tensor(sizes, dtype=torch.long),
        "tree_depth": column(lcbt._tree[kernels.DEPTH]),
        "tree_index": column(lcbt._tree[kernels.INDEX]),
        "tree_left": column(lcbt._tree[kernels.LEFT]),
        "tree_box_low": column(lcbt._boxes[kernels.LOW]),
        "tree_box_high": column(lcbt._boxes[kernels.HIGH]),
    }


def statistics_state(lcbt: CompiledLCBT) -> dict[str, torch.Tensor]:
    """The statistics as the ``stats_*`` tensors of :meth:`LCBT.state_dict`."""
    used = int(lcbt._counters[kernels.SLOTS])
    slots = lcbt._slots[:used]
    pair = slots[:, kernels.PAIR]
    step = pair // lcbt.num_cells
    # Per tree, in insertion (slot) order, as SparseStatistics stores them.
    order = np.argsort(step, kind="stable")
    return {
        "stats_sizes": torch.from_numpy(np.bincount(step, minlength=lcbt.horizon)),
        "stats_cell": torch.from_numpy((pair % lcbt.num_cells)[order]),
        "stats_node": torch.from_numpy(slots[order, kernels.NODE]),
        "stats_count": torch.from_numpy(slots[order, kernels.COUNT]),
        "stats_mean": torch.from_numpy(lcbt._mean[:used][order]),
    }


def load_arrays(lcbt: CompiledLCBT, state: dict[str, torch.Tensor]) -> None:
    """Fills fresh arrays of ``lcbt`` from a :meth:`LCBT.state_dict` of either engine.

    ``state`` must have passed :func:`~torchrl_lcbt.algorithm.state_checks.check_lcbt_state`: the
    kernels index the arrays with its values unchecked.
    """
    sizes = state["tree_sizes"].tolist()
    counts = state["stats_sizes"].tolist()
    used = sum(counts)
    lcbt._allocate(nodes=max(64, max(sizes)), slots=max(1024, used))
    tree, boxes, meta = lcbt._tree, lcbt._boxes, lcbt._meta
    start = 0
    for step, size in enumerate(sizes):
        stop = start + size
        left = state["tree_left"][start:stop].numpy()
        tree[kernels.LEFT, step, :size] = left
        tree[kernels.DEPTH, step, :size] = state["tree_depth"][start:stop].numpy()
        tree[kernels.INDEX, step, :size] = state["tree_index"][start:stop].numpy()
        low = state["tree_box_low"][start:stop].double().numpy()
        high = state["tree_box_high"][start:stop].double().numpy()
        boxes[kernels.LOW, step, :size], boxes[kernels.HIGH, step, :size] = low, high
        boxes[kernels.CENTER, step, :size] = (low + high) / 2
        internal = np.flatnonzero(left >= 0)
        tree[kernels.PARENT, step, left[internal]] = internal
        tree[kernels.PARENT, step, left[internal] + 1] = internal
        node = 0
        while left[node] >= 0:
            node = int(left[node])
        meta[kernels.LEFTMOST, step] = node
        meta[kernels.MAX_DEPTH, step] = int(tree[kernels.DEPTH, step, :size].max())
        start = stop
    meta[kernels.SIZE] = sizes
    lcbt._table = np.full((1 << (4 * 2 * used + 16).bit_length(), 2), -1, dtype=np.int64)
    steps = np.repeat(np.arange(lcbt.horizon, dtype=np.int64), counts)
    entries = kernels.load_slots(
        steps * lcbt.num_cells + state["stats_cell"].numpy().astype(np.int64),
        state["stats_node"].numpy().astype(np.int64),
        state["stats_count"].numpy().astype(np.int64),
        state["stats_mean"].numpy().astype(np.float64),
        lcbt._table,
        lcbt._slots,
        lcbt._mean,
    )
    lcbt._counters[:] = (int(state["episodes"]), sum(sizes), used, entries, 0)
    deepest = int(meta[kernels.MAX_DEPTH].max())
    lcbt._sizes = lcbt._size_table(max(kernels.SIZE_TERMS, 2 * deepest + 2))
