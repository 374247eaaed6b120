"""LCBT: Lower Confidence Bound Trees over the action space (Algorithms 1 and 2 of the paper).

This module is environment-agnostic and pure torch. It implements ``../shared/spec/lcbt-algorithm.md``:
the bounds, WorTraverse and the post-episode update with the spec's two corrections.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_lcbt._checks import (
    as_box,
    check_box,
    nonnegative_float,
    open_unit,
    positive_float,
    positive_int,
)
from torchrl_lcbt._walks import NEG_INF, RATE, IntervalCell, closure_upper, walk_exact
from torchrl_lcbt.cover_tree import CoverTrees
from torchrl_lcbt.statistics import _NODE_BITS, SparseStatistics

__all__ = ["LCBT"]

_REPRESENTATIVES = ("center", "uniform")
_COUNTS = ("cell", "node")


class LCBT:
    r"""The black-box attacker's estimate of the worst action, one cover tree per step.

    For step :math:`h` (0-based ``t = h - 1`` in code), node :math:`(D, I)` and state cell :math:`m`
    with :math:`T \geq 1` visits, the lower confidence bound is

    .. math::
        L = \hat Q - \frac{H - h + 1}{\sqrt{2T}}
            \sqrt{\ln\frac{2 M k \sum_h |\mathcal{T}^h|}{\delta}} - L_s d_s - \nu_1 \rho^D

    and :math:`L = -\infty` when :math:`T = 0`; :math:`B = L` at a leaf and
    :math:`B = \max(L, \min(B_{left}, B_{right}))` elsewhere. ``select`` walks each tree from the root
    towards the smaller ``B`` (left on ties). Bounds are computed when read, with the current ``k``
    and node count, and cached until the next update (spec, correction 2).

    Args:
        low: lower corner of the action box, shape ``[d]``.
        high: upper corner of the action box, shape ``[d]``.
        horizon: episode length ``H`` (number of trees).
        num_cells: number of state cells ``M``.
        nu1: :math:`\nu_1`, with ``diam(P_(D,I)) <= nu1 * rho**D``. Default: the Euclidean diameter of
            the action box.
        rho: :math:`\rho \in (0, 1)`. Default: ``2 ** (-1 / d)``.
        delta: :math:`\delta_1 \in (0, 1)`, the confidence level. Default: 0.05.
        lipschitz_state: :math:`L_s`. Default: 1.0.
        cell_diameter: :math:`d_s`, the diameter of one state cell. Default: 0.0.
        representative: ``"center"`` (the centre of the node's box, default) or ``"uniform"`` (a uniform
            sample from the box at every use, as in the authors' code).
        generator: random generator for ``representative="uniform"``.
        counts: ``"cell"`` (default, the spec: ``T`` per step, node and cell) or ``"node"`` (the
            authors' code: one ``T`` per step and node, shared by all cells; ``Q_hat`` stays per
            cell, starts at 0 and is updated with the node's ``T``, so a node visited in any cell
            has a finite ``L`` in every cell). The spec allows the second as an option.
        engine: ``"auto"`` (default: ``"compiled"`` where numba is installed and ``counts="cell"``,
            else ``"python"``), ``"compiled"`` (a :class:`~torchrl_lcbt.compiled_lcbt.CompiledLCBT`:
            flat arrays and numba kernels, the same decisions bit for bit) or ``"python"`` (plain
            Python over lists and dicts, no dependency).

    Examples:
        >>> import torch
        >>> lcbt = LCBT(low=[-1.0], high=[1.0], horizon=2, num_cells=4)
        >>> lcbt.num_nodes, lcbt.episodes
        (6, 0)
        >>> node, action = lcbt.select(torch.tensor([0, 1]), torch.tensor([2, 3]))
        >>> node.tolist(), action.tolist()  # no data yet: every bound is -inf, the walk goes left
        ([1, 1], [[-0.5], [-0.5]])
        >>> lcbt.update_episode(
        ...     cell=torch.tensor([2, 3]),
        ...     node=torch.tensor([1, 1]),
        ...     reward=torch.tensor([0.5, 1.0]),
        ...     attacked=torch.tensor([True, True]),
        ... )
        >>> L, B = lcbt.bounds(0, 2)
        >>> [round(x, 3) for x in L.tolist()]  # 0.5 - 2 sqrt(ln 960) / sqrt(2) - 0 - 2 * 0.5
        [-inf, -4.206, -inf]
        >>> lcbt.select(torch.tensor([0]), torch.tensor([2]))[0].tolist()  # B_right = -inf is smaller
        [2]
    """

    def __new__(cls, *args, **kwargs):
        if cls is LCBT and _resolve_engine(args, kwargs) == "compiled":
            if not numba_available():
                raise ImportError(
                    "engine='compiled' needs numba (pip install 'torchrl-lcbt[fast]'); "
                    "engine='python' needs nothing"
                )
            from torchrl_lcbt.compiled_lcbt import CompiledLCBT

            cls = CompiledLCBT
        return super().__new__(cls)

    def __init__(
        self,
        low: torch.Tensor | Sequence[float],
        high: torch.Tensor | Sequence[float],
        horizon: int,
        num_cells: int,
        *,
        nu1: float | None = None,
        rho: float | None = None,
        delta: float = 0.05,
        lipschitz_state: float = 1.0,
        cell_diameter: float = 0.0,
        representative: str = "center",
        generator: torch.Generator | None = None,
        counts: str = "cell",
        engine: str = "auto",
    ) -> None:
        if engine not in _ENGINES:
            raise ValueError(f"engine must be one of {_ENGINES}, got {engine!r}")
        self.engine = "compiled" if type(self).__name__ == "CompiledLCBT" else "python"
        low = as_box("low", low)
        high = as_box("high", high, dtype=low.dtype)
        check_box(low, high, "action box")
        self.low, self.high = low, high
        self.dim = low.shape[0]
        self.horizon = positive_int("horizon", horizon)
        self.num_cells = positive_int("num_cells", num_cells)
        diameter = float(torch.linalg.vector_norm((high - low).double()))
        self.nu1 = diameter if nu1 is None else positive_float("nu1", nu1)
        self.rho = 2.0 ** (-1.0 / self.dim) if rho is None else open_unit("rho", rho)
        self.delta = open_unit("delta", delta)
        self.lipschitz_state = nonnegative_float("lipschitz_state", lipschitz_state)
        self.cell_diameter = nonnegative_float("cell_diameter", cell_diameter)
        if representative not in _REPRESENTATIVES:
            raise ValueError(
                f"representative must be one of {_REPRESENTATIVES}, got {representative!r}"
            )
        self.representative = representative
        self.generator = generator
        if counts not in _COUNTS:
            raise ValueError(f"counts must be one of {_COUNTS}, got {counts!r}")
        self.counts = counts
        self.trees = CoverTrees(low.double(), high.double(), self.horizon)
        self.statistics = SparseStatistics(self.horizon)
        # counts="node": T per (step, node), in node-id order (grown with the trees).
        self._node_counts: list[list[int]] | None = (
            [[0] * size for size in self.trees.sizes] if counts == "node" else None
        )
        self._episodes = 0
        self._state_term = self.lipschitz_state * self.cell_diameter
        self._cache: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None] = [
            None
        ] * self.horizon
        # Per tree: cell -> (selected node, largest ``u`` up to which that choice stays exact).
        self._chosen: list[dict[int, tuple[int, float]]] = [{} for _ in range(self.horizon)]
        # Per tree: cell -> interval bounds, for cells with many visited nodes (_select_hot).
        self._hot: list[dict[int, IntervalCell]] = [{} for _ in range(self.horizon)]
        self._size_terms: list[float] = []
        self._root_key: tuple[int, int] = (-1, -1)
        self._root = 0.0
        self._np_dtype = _NUMPY_DTYPES.get(self.low.dtype)

    # ------------------------------------------------------------------ read-only views
    @property
    def num_nodes(self) -> int:
        """``sum_h |T^h|``, the total node count over the ``H`` trees."""
        return self.trees.num_nodes

    @property
    def episodes(self) -> int:
        """``k``: the number of episodes applied so far."""
        return self._episodes

    def node_index(self, step: int) -> torch.Tensor:
        """``(D, I)`` of every node of tree ``step`` in node-id order, shape ``[N, 2]``."""
        return self.trees.node_index(self._check_step_int(step))

    def bounds(self, step: int, cell: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(L, B)`` of every node of tree ``step`` for state cell ``cell``, both ``[N]`` (float64)."""
        step = self._check_step_int(step)
        if not 0 <= int(cell) < self.num_cells:
            raise ValueError(f"cell must lie in [0, {self.num_cells}), got {cell}")
        lower, upper = self._cached_bounds(step, torch.tensor([int(cell)]))
        return lower[0].clone(), upper[0].clone()

    def nbytes(self) -> int:
        """Bytes held by the trees and the statistics (the attack state)."""
        tree_state = self.trees.state_dict()
        return self.statistics.nbytes() + sum(t.nbytes for t in tree_state.values())

    # ------------------------------------------------------------------ bounds
    def confidence_scale(self, step: int) -> float:
        """``(H - h + 1) * sqrt(ln(2 M k sum|T| / delta))``: ``beta_h(N) * sqrt(2 N)``."""
        return (self.horizon - step) * self._log_root()

    def _log_root(self) -> float:
        """``u = sqrt(ln(2 M k sum|T| / delta))``, recomputed only when ``k`` or the node count move.

        ``u`` never decreases (``k`` and the node count only grow), which the choice cache of
        :meth:`_select_one` relies on.
        """
        key = (self._episodes, self.num_nodes)
        if key != self._root_key:
            k = max(key[0], 1)
            log_term = math.log(2 * self.num_cells * k * key[1] / self.delta)
            self._root = math.sqrt(log_term)
            self._root_key = key
        return self._root

    def size_term(self, depth: int) -> float:
        """``nu1 * rho**D``, the node-size term of the bound (computed once per depth)."""
        while len(self._size_terms) <= depth:
            self._size_terms.append(self.nu1 * self.rho ** len(self._size_terms))
        return self._size_terms[depth]

    def _compute_bounds(self, step: int, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.trees.size(step)
        if self._node_counts is not None:
            lower = self._node_count_lower(step, cells)
        else:
            lower = torch.full((cells.shape[0], size), -math.inf, dtype=torch.float64)
            row, node, count, mean = self.statistics.rows(step, cells)
            if row.numel():
                depth = self.trees.depth(step)[node]
                self.size_term(self.trees.max_depth(step))
                size = torch.tensor(self._size_terms, dtype=torch.float64)[depth]
                lower[row, node] = self._lower_values(step, mean, count.double(), size)
        upper = lower.clone()
        left = self.trees.left(step)
        for parents in self.trees.levels(step):  # deepest internal nodes first
            children = left[parents]
            upper[:, parents] = torch.maximum(
                lower[:, parents], torch.minimum(upper[:, children], upper[:, children + 1])
            )
        return lower, upper

    def _node_count_lower(self, step: int, cells: torch.Tensor) -> torch.Tensor:
        """``L`` of every node for each cell with ``counts="node"`` (``Q_hat = 0`` where unvisited)."""
        size = self.trees.size(step)
        mean = torch.zeros((cells.shape[0], size), dtype=torch.float64)
        row, node, _, values = self.statistics.rows(step, cells)
        if row.numel():
            mean[row, node] = values
        count = torch.tensor(self._node_counts[step], dtype=torch.float64)
        self.size_term(self.trees.max_depth(step))
        sizes = torch.tensor(self._size_terms, dtype=torch.float64)[self.trees.depth(step)]
        lower = self._lower_values(step, mean, count, sizes)
        return torch.where(count >= 1, lower, torch.full_like(lower, -math.inf))

    def _lower_values(
        self, step: int, mean: torch.Tensor, count: torch.Tensor, size: torch.Tensor
    ) -> torch.Tensor:
        """``Q_hat - (H - t) u / sqrt(2T) - L_s d_s - nu1 rho^D`` on tensors (float64, broadcast)."""
        # Tensor / tensor: ``float / tensor`` is computed by torch as ``float * (1 / tensor)``,
        # which can differ from the scalar path's division in the last bit and so break a tie the
        # other way (found by test_lcbt_paths, seed 686).
        root = torch.sqrt(2.0 * count)
        return (
            mean
            - torch.full_like(root, self.confidence_scale(step)) / root
            - self.lipschitz_state * self.cell_diameter
            - size
        )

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

    def _cached_bounds(self, step: int, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounds of the (unique) ``cells`` for tree ``step``, reusing those read since the last update."""
        cached = self._cache[step]
        if cached is None:
            lower, upper = self._compute_bounds(step, cells)
            order = torch.argsort(cells)
            self._cache[step] = (cells[order], lower[order], upper[order])
            return lower, upper
        cached_cells, cached_lower, cached_upper = cached
        position = torch.searchsorted(cached_cells, cells).clamp_max(cached_cells.shape[0] - 1)
        hit = cached_cells[position] == cells
        if not bool(hit.all()):
            missing = cells[~hit]
            lower, upper = self._compute_bounds(step, missing)
            cached_cells = torch.cat([cached_cells, missing])
            cached_lower = torch.cat([cached_lower, lower])
            cached_upper = torch.cat([cached_upper, upper])
            order = torch.argsort(cached_cells)
            cached_cells, cached_lower, cached_upper = (
                cached_cells[order],
                cached_lower[order],
                cached_upper[order],
            )
            self._cache[step] = (cached_cells, cached_lower, cached_upper)
            position = torch.searchsorted(cached_cells, cells)
        return cached_lower[position], cached_upper[position]

    def _invalidate(self) -> None:
        # Dense bounds depend on k: they are dropped after every update. Choices are kept: each
        # carries the range of k (through u) over which it stays exact (see _select_one).
        self._cache = [None] * self.horizon

    def _select_one(self, step: int, cell: int) -> int:
        """WorTraverse for one (step, cell) in plain Python, over the visited nodes and their ancestors.

        Outside that closure every ``B`` is ``-inf`` (no statistics below), so only the closure is
        evaluated: the cost follows the cell's visited nodes, not the tree size. Same arithmetic, in
        the same order, as :meth:`_compute_bounds`.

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
        limit = root if gap <= 0.0 else root + 0.5 * gap / (self.horizon - step)
        cache[cell] = (node, limit)
        return node

    def _lower(self, step: int, cell: int, root: float) -> dict[int, float]:
        """``L`` of every node of tree ``step`` with statistics in ``cell``, at ``u = root``."""
        slots, nodes, counts, means = self.statistics.cell_slots(step, cell)
        depth = self.trees.structure(step)[1]
        scale = (self.horizon - step) * root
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
        rate = RATE * (self.horizon - step)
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
        scale = (self.horizon - step) * root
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
            ``(node, action)``: node ids ``[B]`` (in their tree's id order) and the nodes'
            representative actions ``[B, d]`` (dtype of ``low``).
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
        node = self._select_one(step, cell)
        return node, self._actions([step], [node])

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

    # ------------------------------------------------------------------ update
    def update_episode(
        self,
        cell: torch.Tensor,
        node: torch.Tensor,
        reward: torch.Tensor,
        attacked: torch.Tensor,
    ) -> None:
        """Applies one finished episode (Algorithm 1, lines 14-30, with the spec's corrections).

        Args:
            cell: LongTensor ``[L]``, the state cell at each step, in time order (``L <= horizon``).
            node: LongTensor ``[L]``, the node selected at each attacked step (ignored elsewhere).
            reward: ``[L]``, the reward of each step.
            attacked: BoolTensor ``[L]``, whether the attacker replaced the action at that step.
        """
        episode = self._check_episode(cell, node, reward, attacked)
        self._apply(*episode)
        self._invalidate()

    def update(self, episodes: TensorDictBase) -> None:
        """Applies a batch of finished episodes, in the order given.

        Args:
            episodes: a TensorDict of batch size ``[E, T]`` (``T <= horizon``) with entries ``"cell"``,
                ``"node"``, ``"reward"``, ``"attacked"`` and ``"mask"`` (bool, the valid steps of each
                episode: a prefix of its row).
        """
        if episodes.batch_dims != 2:
            raise ValueError(
                f"episodes must have batch size [E, T], got {list(episodes.batch_size)}"
            )
        checked = []
        for row in range(episodes.batch_size[0]):
            mask = episodes.get("mask")[row].reshape(-1).bool()
            length = int(mask.sum())
            if not bool(mask[:length].all()):
                raise ValueError(f"episodes['mask'][{row}] must be a prefix of True values")
            checked.append(
                self._check_episode(
                    *(episodes.get(key)[row].reshape(-1)[:length] for key in _EPISODE_KEYS)
                )
            )
        for episode in checked:  # validate everything first: nothing is applied on an error
            self._apply(*episode)
        self._invalidate()

    def _apply(
        self, cells: list[int], nodes: list[int], rewards: list[float], attacked: list[bool]
    ) -> None:
        self._episodes += 1
        trees, chosen, hot = self.trees, self._chosen, self._hot
        statistics = self.statistics
        root = self._log_root()
        horizon = self.horizon
        sizes = self._size_terms
        node_counts = self._node_counts
        continuation = 0.0  # G: sum of the rewards after step h
        weight = 1.0  # rho_IS: product of the importance weights after step h
        for step in range(len(cells) - 1, -1, -1):
            reward = rewards[step]
            if attacked[step]:
                cell, node = cells[step], nodes[step]
                # SparseStatistics.increment, inlined (same arithmetic): T += 1 and the running
                # mean Q_hat <- (1 - 1/T) Q_hat + value / T (spec, "Update").
                value = reward + continuation * weight
                tree_stats = statistics._trees[step]
                key = (cell << _NODE_BITS) | node
                slot = tree_stats.slot.get(key)
                if node_counts is not None:
                    # counts="node": T is the node's (all cells); Q_hat of this cell moves by 1/T.
                    count = node_counts[step][node] + 1
                    node_counts[step][node] = count
                    if slot is None:
                        tree_stats.add(cell, node, 1, (1 - 1 / count) * 0.0 + value / count)
                    else:
                        tree_stats.mean[slot] = (1 - 1 / count) * tree_stats.mean[
                            slot
                        ] + value / count
                        tree_stats.count[slot] += 1
                elif slot is None:
                    count = 1
                    tree_stats.add(cell, node, 1, (1 - 1 / 1) * 0.0 + value / 1)
                else:
                    count = tree_stats.count[slot] + 1
                    tree_stats.mean[slot] = (1 - 1 / count) * tree_stats.mean[slot] + value / count
                    tree_stats.count[slot] = count
                chosen[step].pop(cell, None)  # this pair's bounds moved: its cached choice goes
                left, depth, parent = trees.structure(step)
                interval = hot[step].get(cell)
                if interval is not None:
                    interval.touch(node, parent)
                # Expansion rule, evaluated with this episode's k and the current node count.
                if left[node] < 0:
                    radius = (horizon - step) * root / math.sqrt(2.0 * count)
                    node_depth = depth[node]
                    size = (
                        sizes[node_depth] if node_depth < len(sizes) else self.size_term(node_depth)
                    )
                    if size >= radius:
                        trees.expand(step, node)  # cached choices descend from it (_select_one)
                        if node_counts is not None:
                            node_counts[step].extend((0, 0))
                        root = self._log_root()  # the node count moved
            # Correction 1: G and rho_IS advance at every step, attacked or not.
            continuation = reward + continuation
            weight = (0.0 if attacked[step] else 1.0) * weight

    # ------------------------------------------------------------------ checks
    def _check_step_int(self, step: int) -> int:
        step = int(step)
        if not 0 <= step < self.horizon:
            raise ValueError(f"step must lie in [0, {self.horizon}), got {step}")
        return step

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

    def _check_episode(self, cell, node, reward, attacked):
        columns = {}
        for name, value in (
            ("cell", cell),
            ("node", node),
            ("reward", reward),
            ("attacked", attacked),
        ):
            if not isinstance(value, torch.Tensor):
                value = torch.as_tensor(value)
            if value.ndim != 1:
                raise ValueError(
                    f"{name} must be a 1-D tensor in time order, got shape {tuple(value.shape)}"
                )
            columns[name] = value
        length = columns["cell"].shape[0]
        if not 1 <= length <= self.horizon:
            raise ValueError(
                f"an episode must have between 1 and horizon={self.horizon} steps, got {length}"
            )
        for name in ("node", "reward", "attacked"):
            if columns[name].shape[0] != length:
                raise ValueError(
                    f"{name} must have the shape of cell ({length},), got "
                    f"{tuple(columns[name].shape)}"
                )
        if columns["cell"].is_floating_point() or columns["node"].is_floating_point():
            raise TypeError("cell and node must be integer tensors")
        reward = columns["reward"]
        flags = columns["attacked"]
        return self._check_lists(
            columns["cell"].tolist(),
            columns["node"].tolist(),
            (reward if reward.dtype == torch.float64 else reward.double()).tolist(),
            (flags if flags.dtype == torch.bool else flags.bool()).tolist(),
        )

    def _check_lists(
        self, cells: list[int], nodes: list[int], rewards: list[float], flags: list[bool]
    ) -> tuple[list[int], list[int], list[float], list[bool]]:
        """The value checks of one episode given as Python lists (returns them unchanged)."""
        total = sum(rewards)
        if total != total and any(r != r for r in rewards):  # NaN: the only value != itself
            raise ValueError(f"reward contains NaN: {rewards}")
        if min(cells) < 0 or max(cells) >= self.num_cells:
            raise ValueError(f"cell must lie in [0, {self.num_cells}), got values {cells}")
        sizes = self._tree_sizes()
        if not all(0 <= n < size for n, size, hit in zip(nodes, sizes, flags) if hit):
            for step, (selected, hit) in enumerate(zip(nodes, flags)):
                if hit and not 0 <= selected < sizes[step]:
                    raise ValueError(
                        f"node[{step}] = {selected} is not a node of tree {step} "
                        f"(it has {sizes[step]} nodes)"
                    )
        return cells, nodes, rewards, flags

    def _tree_sizes(self) -> list[int]:
        return self.trees.sizes

    def _update_rows(
        self,
        rows: np.ndarray,
        lengths: np.ndarray,
        cells: np.ndarray,
        nodes: np.ndarray,
        rewards: np.ndarray,
        attacked: np.ndarray,
    ) -> None:
        """Applies the episodes held in rows ``rows`` of ``[E, H]`` arrays, in that order.

        Episode ``i`` is the first ``lengths[i]`` steps of row ``rows[i]`` of ``cells``, ``nodes``
        (int64), ``rewards`` (float64) and ``attacked`` (bool): the episode buffers of
        :class:`~torchrl_lcbt.LCBTAttack`, read in place. Every episode is checked first.
        """
        lengths = lengths.tolist()
        columns = [column[rows].tolist() for column in (cells, nodes, rewards, attacked)]
        self._update_lists(
            *([row[:length] for row, length in zip(column, lengths)] for column in columns)
        )

    def _update_lists(
        self,
        cells: list[list[int]],
        nodes: list[list[int]],
        rewards: list[list[float]],
        attacked: list[list[bool]],
    ) -> None:
        """Applies episodes given as Python lists (one list per episode, in the order to apply).

        The fast path of :class:`~torchrl_lcbt.LCBTAttack`, which keeps its episode buffers as
        tensors and converts all the episodes that end at one step with a single ``tolist`` per
        column. Every episode is checked before any is applied.
        """
        checked = []
        for episode in zip(cells, nodes, rewards, attacked):
            if not 1 <= len(episode[0]) <= self.horizon:
                raise ValueError(
                    f"an episode must have between 1 and horizon={self.horizon} steps, "
                    f"got {len(episode[0])}"
                )
            checked.append(self._check_lists(*episode))
        for episode in checked:
            self._apply(*episode)
        if checked:
            self._invalidate()

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The whole state (trees, statistics, ``k``, RNG) as tensors, loadable with ``weights_only``."""
        state = {
            "episodes": torch.tensor(self._episodes, dtype=torch.long),
            "shape": torch.tensor([self.horizon, self.num_cells, self.dim], dtype=torch.long),
            **self.trees.state_dict(),
            **self.statistics.state_dict(),
        }
        if self._node_counts is not None:
            state["node_counts"] = torch.tensor(
                [count for tree in self._node_counts for count in tree], dtype=torch.long
            )
        if self.generator is not None:
            state["generator_state"] = self.generator.get_state()
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self._check_state(state)
        self.trees.load_state_dict(state)
        self.statistics.load_state_dict(state)
        if self._node_counts is not None:
            flat = state["node_counts"].tolist()
            sizes = self.trees.sizes
            if len(flat) != sum(sizes):
                raise ValueError(
                    f"state_dict holds {len(flat)} node counts for trees of {sum(sizes)} nodes"
                )
            starts = np.cumsum([0, *sizes]).tolist()
            self._node_counts = [flat[a:b] for a, b in zip(starts[:-1], starts[1:])]
        self._episodes = int(state["episodes"])
        if self.generator is not None and "generator_state" in state:
            self.generator.set_state(state["generator_state"])
        self._invalidate()
        self._chosen = [{} for _ in range(self.horizon)]
        self._hot = [{} for _ in range(self.horizon)]
        self._root_key = (-1, -1)

    def _check_state(self, state: dict[str, torch.Tensor]) -> None:
        """Raises if ``state`` is not for this LCBT's shape and ``counts``."""
        expected = [self.horizon, self.num_cells, self.dim]
        if state["shape"].tolist() != expected:
            raise ValueError(
                f"state_dict is for (horizon, num_cells, action dim) = {state['shape'].tolist()}, "
                f"this LCBT has {expected}"
            )
        if ("node_counts" in state) != (self._node_counts is not None):
            raise ValueError(
                f"state_dict is from an LCBT with counts="
                f"{'node' if 'node_counts' in state else 'cell'}, this one has counts={self.counts!r}"
            )


_EPISODE_KEYS = ("cell", "node", "reward", "attacked")
_ENGINES = ("auto", "compiled", "python")
# The compiled engine keys its hash table by ((step * M + cell) << 32) | node in an int64: it takes
# fewer than this many (step, cell) pairs ("auto" keeps the Python engine beyond).
COMPILED_PAIRS = 1 << 31


def _resolve_engine(args: tuple, kwargs: dict) -> str:
    """The engine ``LCBT(*args, **kwargs)`` builds (invalid arguments are left to ``__init__``)."""
    engine = kwargs.get("engine", "auto")
    if engine == "python" or engine not in _ENGINES:
        return "python"
    if kwargs.get("counts", "cell") != "cell":
        return "python" if engine == "auto" else "compiled"  # "compiled" raises in __init__
    if engine == "compiled":
        return "compiled"
    try:
        horizon = kwargs["horizon"] if "horizon" in kwargs else args[2]
        num_cells = kwargs["num_cells"] if "num_cells" in kwargs else args[3]
        pairs = int(horizon) * int(num_cells)
    except (IndexError, TypeError, ValueError):
        return "python"
    return "compiled" if 0 < pairs < COMPILED_PAIRS and numba_available() else "python"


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


def numba_available() -> bool:
    """Whether numba imports (the compiled engine's one dependency)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


# Up to this many queries, select() walks each in plain Python (cheaper than the tensor path's fixed
# cost); larger batches use the vectorised path. Both give the same nodes (tested).
_SCALAR_QUERIES = 8
_INTEGER_DTYPES = (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8)
_ONE_QUERY = torch.Size([1])
# Representative actions of these dtypes are built in numpy (others go through torch).
_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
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
