"""WorTraverse (Algorithm 2): the walks that choose the worst node of a tree for a state cell.

The selection half of :class:`~torchrl_lcbt.LCBT`, as a mixin: one query walks the cell's visited
closure in plain Python (with a choice cache and interval bounds for busy cells), many queries pick
per tree between those walks and the dense path over whole trees (:meth:`LCBT._cached_bounds`). Every
path takes the same decisions (tested); the rules are those of ``docs/algorithm.md``, "Selection".
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchrl_lcbt.algorithm.statistics import _NODE_BITS
from torchrl_lcbt.algorithm.walks import NEG_INF, RATE, IntervalCell, closure_upper, walk_exact

__all__ = ["WorstNodeSelection"]

# Up to this many queries, select() walks each in plain Python (cheaper than the tensor path's fixed
# cost); larger batches use the vectorised path. Both give the same nodes (tested).
_SCALAR_QUERIES = 8
_INTEGER_DTYPES = (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8)
_ONE_QUERY = torch.Size([1])
# A cell with this many visited nodes of a tree is walked from interval bounds (_select_hot), and
# at most _HOT_CELLS such cells are kept per tree (all dropped at once past it): bounds memory.
_HOT_ENTRIES = 6
_HOT_CELLS = 4096
# At most this many cached choices per tree (they are dropped all at once past it): bounds memory.
_CHOICE_CACHE = 1 << 16
# Cost model of _select_many, in rough Python-operation units: the dense path's cost per tree level,
# and the scalar walk's per visited (cell, node) entry.
_DENSE_FIXED = 400
_SCALAR_PER_ENTRY = 4


def _one_query(step, cell) -> bool:
    """Whether ``select(step, cell)`` is one query: two integer tensors of shape ``[1]``."""
    return (
        type(step) is torch.Tensor
        and type(cell) is torch.Tensor
        and step.shape == _ONE_QUERY
        and cell.shape == _ONE_QUERY
        and step.dtype in _INTEGER_DTYPES
        and cell.dtype in _INTEGER_DTYPES
    )


class WorstNodeSelection:
    """``select`` and its paths; mixed into :class:`~torchrl_lcbt.LCBT` (reads its trees and statistics)."""

    def _select_node_counts(self, steps: list[int], cells: list[int]) -> list[int]:
        """WorTraverse with ``counts="node"``: the dense bounds of each distinct (step, cell)."""
        chosen: dict[tuple[int, int], int] = {}
        by_step: dict[int, set[int]] = {}
        for t, m in zip(steps, cells):
            by_step.setdefault(t, set()).add(m)
        for t, distinct in by_step.items():
            ordered = sorted(distinct)
            found = self._select_dense(t, torch.tensor(ordered)).tolist()
            chosen.update(((t, m), n) for m, n in zip(ordered, found))
        return [chosen[(t, m)] for t, m in zip(steps, cells)]

    def _select_one(self, step: int, cell: int) -> int:
        """WorTraverse for one (step, cell) in plain Python, over the visited nodes and their ancestors.

        Outside that closure every ``B`` is ``-inf`` (no statistics below), so only the closure is
        evaluated: the cost follows the cell's visited nodes, not the tree size. Same arithmetic, in
        the same order, as :meth:`_compute_bounds`. (``step`` is a tree index, and ``H - t`` below
        the tree's width factor, ``LCBT._widths``: the first step's of its block.)

        The choice is cached with the largest ``u`` (:meth:`_log_root`) for which it is exact. Between
        two updates of this (step, cell) and two expansions of this tree, only ``u`` moves: every
        ``L = Q_hat - (H - t) u / sqrt(2T) - L_s d_s - nu1 rho^D`` moves by at most
        ``(H - t) du / sqrt(2)`` and so does every ``B`` (a max/min of ``L``s), while which ``B`` are
        ``-inf`` does not change. A comparison ``B_left <= B_right`` of the walk whose finite sides
        differ by ``g`` (less a rounding margin) therefore cannot flip before ``u`` has grown by
        ``g / (sqrt(2) (H - t))``; ``0.5 g / (H - t)`` is used. An update of the pair drops its
        cached choice (:meth:`_apply`); an expansion below a cached leaf (driven by other cells) only
        adds ``-inf`` bounds for this cell, so the cached walk continues left from that leaf.
        """
        if self._node_counts is not None:
            return self._select_node_counts([step], [cell])[0]
        root = self._log_root()
        cache = self._chosen[step]
        hit = cache.get(cell)
        if hit is not None and root <= hit[1]:
            # The tree may have grown below the cached leaf since (expansions driven by other
            # cells): every B there is -inf for this cell, so the walk goes on to the left.
            node, left = hit[0], self.trees.structure(step)[0]
            while left[node] >= 0:
                node = left[node]
            return node
        slots = self.statistics.cell_slots(step, cell)[0]
        if not slots:
            return self.trees.leftmost(step)  # every B is -inf: the walk goes left to a leaf
        hot = self._hot[step]
        if cell in hot or len(slots) >= _HOT_ENTRIES:
            return self._select_hot(step, cell, root)
        left, _, parent = self.trees.structure(step)
        node, gap = walk_exact(closure_upper(self._lower(step, cell, root), left, parent), left)
        if len(cache) >= _CHOICE_CACHE:
            cache.clear()
        limit = root if gap <= 0.0 else root + 0.5 * gap / self._widths[step]
        cache[cell] = (node, limit)
        return node

    def _lower(self, step: int, cell: int, root: float) -> dict[int, float]:
        """``L`` of every node of tree ``step`` with statistics in ``cell``, at ``u = root``."""
        slots, nodes, counts, means = self.statistics.cell_slots(step, cell)
        depth = self.trees.structure(step)[1]
        scale = self._widths[step] * root
        state_term = self._state_term
        self.size_term(self.trees.max_depth(step))
        sizes = self._size_terms
        lower = {}
        for slot in slots:
            node = nodes[slot]
            lower[node] = (
                means[slot]
                - scale / math.sqrt(2.0 * counts[slot])
                - state_term
                - sizes[depth[node]]
            )
        return lower

    def _select_hot(self, step: int, cell: int, root: float) -> int:
        """The walk of a cell with many visited nodes, from interval bounds (:mod:`._walks`)."""
        hot = self._hot[step]
        left, depth, parent = self.trees.structure(step)
        rate = RATE * self._widths[step]
        state = hot.get(cell)
        if state is None:
            if len(hot) >= _HOT_CELLS:
                hot.clear()
            state = hot[cell] = IntervalCell()
            state.reset(closure_upper(self._lower(step, cell, root), left, parent), root)
            return state.walk(left, root, rate)
        lower_of = self._lower_of(step, cell, root, depth)
        if state.dirty:
            state.refresh(left, root, rate, lower_of)
        node = state.walk(left, root, rate)
        if node is None:
            # Undecided at state.stuck: settle the closure below it exactly, and walk again (the
            # decisions above it were certain; everything below is now exact).
            state.settle(state.stuck, left, root, rate, lower_of)
            node = state.walk(left, root, rate)
        return node

    def _lower_of(self, step: int, cell: int, root: float, depth: list[int]):
        """``node -> L`` of one (step, cell) at ``u = root`` (``-inf`` without statistics)."""
        scale = self._widths[step] * root
        state_term = self._state_term
        self.size_term(self.trees.max_depth(step))
        sizes = self._size_terms
        # SparseStatistics.get, inlined: the (cell, node) hash of this tree.
        tree_stats = self.statistics._trees[step]
        slot_of, counts, means = tree_stats.slot.get, tree_stats.count, tree_stats.mean
        base = cell << _NODE_BITS

        def lower_of(node: int) -> float:
            slot = slot_of(base | node)
            if slot is None:
                return NEG_INF
            count = counts[slot]
            if count == 0:
                return NEG_INF
            return means[slot] - scale / math.sqrt(2.0 * count) - state_term - sizes[depth[node]]

        return lower_of

    # ------------------------------------------------------------------ WorTraverse
    def _walk(self, step: int, upper: torch.Tensor) -> torch.Tensor:
        """Algorithm 2 for each row of ``upper``: left child if ``B_left <= B_right``, else right."""
        left = self.trees.left(step)
        node = torch.zeros(upper.shape[0], dtype=torch.long)
        for _ in range(self.trees.max_depth(step)):
            child = left[node]
            active = child >= 0
            if not bool(active.any()):
                break
            child = child.clamp_min(0)
            b_left = upper.gather(1, child.unsqueeze(1)).squeeze(1)
            b_right = upper.gather(1, (child + 1).unsqueeze(1)).squeeze(1)
            node = torch.where(active, child + (b_left > b_right).long(), node)
        return node

    def _select_dense(self, step: int, cells: torch.Tensor) -> torch.Tensor:
        """The vectorised path: bounds of whole trees for the unique ``cells``, then the walks."""
        _, upper = self._cached_bounds(step, cells)
        return self._walk(step, upper)

    def select(self, step: torch.Tensor, cell: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Selects the worst node for each ``(step, cell)`` pair (WorTraverse).

        Args:
            step: LongTensor ``[B]`` of 0-based step indices.
            cell: LongTensor ``[B]`` of state cells.

        Returns:
            ``(node, action)``: node ids ``[B]`` (in their tree's id order: the tree of each step,
            :meth:`tree_of`) and the nodes' representative actions ``[B, d]`` (dtype of ``low``).
        """
        if _one_query(step, cell):
            # One query (a single env's step): the checks of _check_long, on two ints. Anything out
            # of range goes through the general path below, which raises the usual errors.
            t, m = step.item(), cell.item()
            if 0 <= t < self.horizon and 0 <= m < self.num_cells:
                node, action = self._select_pair(t, m)
                return torch.from_numpy(np.array([node], dtype=np.int64)), action
        steps = self._check_long("step", step, self.horizon)
        cells = self._check_long("cell", cell, self.num_cells)
        if len(cells) != len(steps):
            raise ValueError(
                f"step and cell must have the same shape, got {tuple(step.shape)} and "
                f"{tuple(cell.shape)}"
            )
        if self.step_bucket != 1:
            tree_of = self._tree_of
            steps = [tree_of[t] for t in steps]  # from here on, tree indices
        if self._node_counts is not None:
            nodes = self._select_node_counts(steps, cells)
        elif len(steps) <= _SCALAR_QUERIES:
            nodes = [self._select_one(t, m) for t, m in zip(steps, cells)]
        else:
            nodes = self._select_many(steps, cells)
        return self._output(steps, nodes)

    def _select_pair(self, step: int, cell: int) -> tuple[int, torch.Tensor]:
        """One query on Python ints: ``(node, action [1, d])``, as :meth:`select` computes them."""
        if not (0 <= step < self.horizon and 0 <= cell < self.num_cells):
            # The general path raises the usual errors.
            self._check_long("step", torch.tensor([step]), self.horizon)
            self._check_long("cell", torch.tensor([cell]), self.num_cells)
        tree = self._tree_of[step]
        node = self._select_one(tree, cell)
        return node, self._actions([tree], [node])

    def _select_many(self, steps: list[int], cells: list[int]) -> list[int]:
        """Many queries: each distinct (step, cell) once, by the scalar walk or the dense path.

        Per tree, the dense path (:meth:`_compute_bounds` over every node, for all the tree's
        uncached cells at once) pays a fixed number of tensor operations per tree level, the scalar
        walk a few Python operations per visited node: the cheaper estimate is taken. Both give the
        same nodes (tested).
        """
        width = self.num_cells
        chosen: dict[int, int] = {}
        pending: dict[int, list[int]] = {}
        root = self._log_root()
        caches, structure = self._chosen, self.trees.structure
        for t, m in zip(steps, cells):
            key = t * width + m
            if key in chosen:
                continue
            hit = caches[t].get(m)
            if hit is not None and root <= hit[1]:
                # A cache hit, as in _select_one: the walk goes on left below the cached node
                # (expansions driven by other cells only add -inf bounds for this one).
                node, left = hit[0], structure(t)[0]
                while left[node] >= 0:
                    node = left[node]
                chosen[key] = node
            else:
                chosen[key] = -1
                pending.setdefault(t, []).append(m)
        for t, missing in pending.items():
            by_cell = self.statistics._trees[t].by_cell  # cell_size(), inlined
            sizes = [len(by_cell.get(m, ())) for m in missing]
            entries = sum(sizes)
            dense_cost = _DENSE_FIXED * (self.trees.max_depth(t) + 1) + len(missing) * (
                self.trees.size(t) // 16
            )
            if entries * _SCALAR_PER_ENTRY > dense_cost and len(missing) > 1:
                found = self._select_dense(t, torch.tensor(missing)).tolist()
                for m, node in zip(missing, found):
                    chosen[t * width + m] = node
            else:
                # A cell without statistics in this tree has every B = -inf: the walk goes left
                # (what _select_one returns for it; it holds no cached choice either).
                leftmost = self.trees.leftmost(t)
                for m, size in zip(missing, sizes):
                    chosen[t * width + m] = self._select_one(t, m) if size else leftmost
        return [chosen[t * width + m] for t, m in zip(steps, cells)]

    def _output(self, steps: list[int], nodes: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(node [B], action [B, d])`` tensors for the selected nodes, in query order."""
        node = torch.from_numpy(np.array(nodes, dtype=np.int64).reshape(len(nodes)))
        return node, self._actions(steps, nodes, node)

    def _actions(
        self, steps: list[int], nodes: list[int], node: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The representative actions ``[B, d]`` of the selected nodes (``node``: them as a tensor)."""
        count = len(nodes)
        if self.representative == "center" and self._np_dtype is not None:
            if count <= _SCALAR_QUERIES:
                centers = self.trees.py_centers
                rows = [centers(t)[n] for t, n in zip(steps, nodes)]
                action = np.array(rows, dtype=self._np_dtype).reshape(count, self.dim)
            else:
                action = np.empty((count, self.dim), dtype=self._np_dtype)
                step_array, node_array = np.array(steps), np.array(nodes, dtype=np.int64)
                for tree_step in sorted(set(steps)):
                    rows = step_array == tree_step
                    action[rows] = self.trees.np_centers(tree_step)[node_array[rows]]
            return torch.from_numpy(action)
        if node is None:
            node = torch.tensor(nodes, dtype=torch.long)
        low = torch.empty(count, self.dim, dtype=torch.float64)
        high = torch.empty_like(low)
        step = torch.tensor(steps, dtype=torch.long)
        for tree_step in sorted(set(steps)):
            mask = step == tree_step
            low[mask], high[mask] = self.trees.boxes(tree_step, node[mask])
        if self.representative == "center":
            return ((low + high) / 2).to(self.low.dtype)
        # One draw for the whole batch, in query order.
        noise = torch.rand(low.shape, dtype=low.dtype, generator=self.generator)
        return (low + (high - low) * noise).to(self.low.dtype)

    # ------------------------------------------------------------------ checks
    @staticmethod
    def _check_long(name: str, value: torch.Tensor, bound: int) -> list[int]:
        """Validates a ``[B]`` (or scalar) integer tensor and returns it as a Python list."""
        if not isinstance(value, torch.Tensor):
            value = torch.as_tensor(value)
        if value.dtype not in _INTEGER_DTYPES:
            raise TypeError(f"{name} must be an integer tensor, got dtype {value.dtype}")
        if value.ndim > 1:
            raise ValueError(f"{name} must have shape [B], got {tuple(value.shape)}")
        if value.ndim == 0:
            value = value.reshape(1)
        if value.numel() <= _SCALAR_QUERIES:
            values = value.tolist()
            bad = any(not 0 <= v < bound for v in values)
        else:
            bad = bool(value.min() < 0) or bool(value.max() >= bound)
            values = value.tolist() if not bad else []
        if bad:
            raise ValueError(f"{name} must lie in [0, {bound}), got values {value.tolist()}")
        return values
