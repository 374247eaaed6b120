"""LCBT: Lower Confidence Bound Trees over the action space (Algorithms 1 and 2 of the paper).

This module is environment-agnostic and pure torch: the construction, the bounds and the persistence
of :class:`LCBT`; WorTraverse is in :mod:`.selection`, the post-episode update in :mod:`.updates`.
The exact rules, including where the paper's pseudo-code is ambiguous, are in ``docs/algorithm.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from torchrl_lcbt._checks import (
    as_box,
    check_box,
    nonnegative_float,
    open_unit,
    positive_float,
    positive_int,
)
from torchrl_lcbt.algorithm.cover_tree import CoverTrees
from torchrl_lcbt.algorithm.engine import ENGINES, engine_class, resolve_engine
from torchrl_lcbt.algorithm.selection import WorstNodeSelection
from torchrl_lcbt.algorithm.state_checks import check_lcbt_state
from torchrl_lcbt.algorithm.statistics import SparseStatistics
from torchrl_lcbt.algorithm.updates import EpisodeUpdates

__all__ = ["LCBT"]

_REPRESENTATIVES = ("center", "uniform")
_COUNTS = ("cell", "node")


class LCBT(WorstNodeSelection, EpisodeUpdates):
    r"""The black-box attacker's estimate of the worst action, one cover tree per step (or block).

    For step :math:`h` (0-based ``t = h - 1`` in code), node :math:`(D, I)` and state cell :math:`m`
    with :math:`T \geq 1` visits, the lower confidence bound is

    .. math::
        L = \hat Q - \frac{H - h + 1}{\sqrt{2T}}
            \sqrt{\ln\frac{2 M k \sum_h |\mathcal{T}^h|}{\delta}} - L_s d_s - \nu_1 \rho^D

    and :math:`L = -\infty` when :math:`T = 0`; :math:`B = L` at a leaf and
    :math:`B = \max(L, \min(B_{left}, B_{right}))` elsewhere. ``select`` walks each tree from the root
    towards the smaller ``B`` (left on ties). Bounds are computed when read, with the current ``k``
    and node count, and cached until the next update (docs/algorithm.md, "Bounds").

    Args:
        low: lower corner of the action box, shape ``[d]``.
        high: upper corner of the action box, shape ``[d]``.
        horizon: episode length ``H`` (the number of trees with ``step_bucket=1``).
        num_cells: number of state cells ``M``.
        cell_diameter: :math:`d_s`, the diameter of one state cell (required: the bound's state
            term is :math:`L_s d_s`; pass the partition's ``diameter``, or build the attack with
            :meth:`LCBTAttack.from_env <torchrl_lcbt.LCBTAttack.from_env>`, which does).
        nu1: :math:`\nu_1`, with ``diam(P_(D,I)) <= nu1 * rho**D``. Default: the Euclidean diameter of
            the action box.
        rho: :math:`\rho \in (0, 1)`. Default: ``2 ** (-1 / d)``.
        delta: :math:`\delta_1 \in (0, 1)`, the confidence level. Default: 0.05.
        lipschitz_state: :math:`L_s`. Default: 1.0.
        representative: ``"center"`` (the centre of the node's box, default) or ``"uniform"`` (a uniform
            sample from the box at every use, as in the authors' code).
        generator: random generator for ``representative="uniform"``.
        counts: ``"cell"`` (default, docs/algorithm.md: ``T`` per step, node and cell) or ``"node"`` (the
            authors' code: one ``T`` per step and node, shared by all cells; ``Q_hat`` stays per
            cell, starts at 0 and is updated with the node's ``T``, so a node visited in any cell
            has a finite ``L`` in every cell). docs/algorithm.md allows the second as an option.
        confidence_width: ``c > 0``, a scale on the confidence width: ``beta_h`` becomes
            ``c beta_h`` in the bounds and in the expansion rule (docs/algorithm.md, "Bounds").
            Default ``1``, the paper's bound; ``c < 1`` trades the bound's guarantee for fewer
            exploratory replacements (the Python engine only).
        step_bucket: ``S``, steps per tree, an int in ``[1, H]``: ``ceil(H / S)`` trees, step
            ``t`` (0-based) uses tree ``t // S`` (docs/algorithm.md, "Partition", long horizons).
            Every step of a block puts its own value into the block's tree; the width factor
            ``H - h + 1`` is the block's first step's (the largest of the block) in the bounds and
            the expansion rule; ``sum_h |T^h|`` sums the ``ceil(H / S)`` trees. Default ``1``, one
            tree per step (the paper's). ``S > 1`` averages values of different remaining
            horizons in one ``Q_hat``: Theorem 2 no longer applies (the Python engine only).
            The public methods (``select``, ``bounds``, ``node_index``, the updates) take real
            steps; ``trees`` and ``statistics`` are indexed by tree (:meth:`tree_of`).
        engine: ``"auto"`` (default: ``"compiled"`` where numba is installed, ``counts="cell"``,
            ``confidence_width=1`` and ``step_bucket=1``,
            else ``"python"``), ``"compiled"`` (a :class:`~torchrl_lcbt.algorithm.compiled.CompiledLCBT`:
            flat arrays and numba kernels, the same decisions bit for bit) or ``"python"`` (plain
            Python over lists and dicts, no dependency).

    Examples:
        >>> import torch
        >>> lcbt = LCBT(low=[-1.0], high=[1.0], horizon=2, num_cells=4, cell_diameter=0.0)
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

    #: The engine of this class (:class:`~torchrl_lcbt.algorithm.compiled.CompiledLCBT`: ``"compiled"``).
    engine = "python"

    def __new__(cls, *args, **kwargs):
        if cls is LCBT:
            engine = resolve_engine(args, kwargs)
            if engine != "python":
                cls = engine_class(engine)
        return super().__new__(cls)

    def __init__(
        self,
        low: torch.Tensor | Sequence[float],
        high: torch.Tensor | Sequence[float],
        horizon: int,
        num_cells: int,
        *,
        cell_diameter: float,
        nu1: float | None = None,
        rho: float | None = None,
        delta: float = 0.05,
        lipschitz_state: float = 1.0,
        representative: str = "center",
        generator: torch.Generator | None = None,
        counts: str = "cell",
        confidence_width: float = 1.0,
        step_bucket: int = 1,
        engine: str = "auto",
    ) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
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
        self.confidence_width = positive_float("confidence_width", confidence_width)
        if isinstance(step_bucket, bool) or not isinstance(step_bucket, int):
            raise ValueError(
                f"step_bucket must be an int in [1, horizon={self.horizon}], got {step_bucket!r}"
            )
        if not 1 <= step_bucket <= self.horizon:
            raise ValueError(
                f"step_bucket must be an int in [1, horizon={self.horizon}], got {step_bucket}"
            )
        self.step_bucket = step_bucket
        #: ``ceil(H / S)``, the number of cover trees.
        self.num_trees = -(-self.horizon // step_bucket)
        # Per step, its tree; per tree, the width factor H - h + 1 of its first step h = b B + 1
        # (docs/algorithm.md, "Partition"): with S = 1, tree t and factor H - t, as without buckets.
        self._tree_of = [step // step_bucket for step in range(self.horizon)]
        self._widths = [self.horizon - tree * step_bucket for tree in range(self.num_trees)]
        self.trees = CoverTrees(low.double(), high.double(), self.num_trees)
        self.statistics = SparseStatistics(self.num_trees)
        # counts="node": T per (step, node), in node-id order (grown with the trees).
        self._node_counts: list[list[int]] | None = (
            [[0] * size for size in self.trees.sizes] if counts == "node" else None
        )
        self._episodes = 0
        self._state_term = self.lipschitz_state * self.cell_diameter
        self._cache: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None] = [
            None
        ] * self.num_trees
        # Per tree: cell -> (selected node, largest ``u`` up to which that choice stays exact).
        self._chosen: list[dict[int, tuple[int, float]]] = [{} for _ in range(self.num_trees)]
        # Per tree: cell -> interval bounds, for cells with many visited nodes (_select_hot).
        self._hot: list[dict] = [{} for _ in range(self.num_trees)]
        self._size_terms: list[float] = []
        self._root_key: tuple[int, int] = (-1, -1)
        self._root = 0.0
        self._np_dtype = _NUMPY_DTYPES.get(self.low.dtype)

    # ------------------------------------------------------------------ read-only views
    @property
    def num_nodes(self) -> int:
        """``sum_h |T^h|``, the total node count over the trees (``H`` of them, or ``ceil(H / S)``)."""
        return self.trees.num_nodes

    @property
    def episodes(self) -> int:
        """``k``: the number of episodes applied so far."""
        return self._episodes

    def tree_of(self, step: int) -> int:
        """The tree of 0-based step ``step``: ``step // step_bucket`` (``step`` itself by default).

        Examples:
            >>> lcbt = LCBT([-1.0], [1.0], horizon=5, num_cells=1, cell_diameter=0.0, step_bucket=2)
            >>> lcbt.num_trees, [lcbt.tree_of(t) for t in range(5)], lcbt.engine
            (3, [0, 0, 1, 1, 2], 'python')
        """
        return self._tree_of[self._check_step_int(step)]

    def node_index(self, step: int) -> torch.Tensor:
        """``(D, I)`` of every node of the tree of ``step`` in node-id order, shape ``[N, 2]``."""
        return self.trees.node_index(self.tree_of(step))

    def bounds(self, step: int, cell: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(L, B)`` of every node of the tree of ``step`` for cell ``cell``, both ``[N]`` (float64)."""
        tree = self.tree_of(step)
        if not 0 <= int(cell) < self.num_cells:
            raise ValueError(f"cell must lie in [0, {self.num_cells}), got {cell}")
        lower, upper = self._cached_bounds(tree, torch.tensor([int(cell)]))
        return lower[0].clone(), upper[0].clone()

    def nbytes(self) -> int:
        """Bytes held by the trees and the statistics (the attack state)."""
        tree_state = self.trees.state_dict()
        return self.statistics.nbytes() + sum(t.nbytes for t in tree_state.values())

    # ------------------------------------------------------------------ bounds
    def confidence_scale(self, step: int) -> float:
        """``(H - h + 1) * sqrt(ln(2 M k sum|T| / delta))``: ``beta_h(N) * sqrt(2 N)``.

        ``h`` is the first step of the block of ``step`` (``step`` itself with ``step_bucket=1``).
        """
        return self._tree_scale(self.tree_of(step))

    def _tree_scale(self, tree: int) -> float:
        """:meth:`confidence_scale` of tree ``tree``: its width factor times ``u``."""
        return self._widths[tree] * self._log_root()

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
            if self.confidence_width != 1.0:
                # docs/algorithm.md, "Bounds": the confidence_width option scales beta_h everywhere
                # it enters (the bounds and the expansion rule); the default leaves u untouched.
                self._root *= self.confidence_width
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
            - torch.full_like(root, self._tree_scale(step)) / root
            - self.lipschitz_state * self.cell_diameter
            - size
        )

    def _cached_bounds(self, step: int, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounds of the (unique) ``cells`` for tree ``step``, reusing those read since the last update.

        Here and in the other private methods of both mixins, ``step`` is a tree index (a step
        with ``step_bucket=1``); the public methods map steps to trees (:meth:`tree_of`).
        """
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
        self._cache = [None] * self.num_trees

    # ------------------------------------------------------------------ checks
    def _check_step_int(self, step: int) -> int:
        step = int(step)
        if not 0 <= step < self.horizon:
            raise ValueError(f"step must lie in [0, {self.horizon}), got {step}")
        return step

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The whole state (trees, statistics, ``k``, ``step_bucket``, RNG) as tensors, loadable with
        ``weights_only``."""
        state = {
            "episodes": torch.tensor(self._episodes, dtype=torch.long),
            "shape": torch.tensor([self.horizon, self.num_cells, self.dim], dtype=torch.long),
            "step_bucket": torch.tensor(self.step_bucket, dtype=torch.long),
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
        """Replaces the whole state by ``state`` (a :meth:`state_dict` of either engine).

        The state is checked in full before anything is installed
        (:func:`~torchrl_lcbt.algorithm.state_checks.check_lcbt_state`: keys, dtypes, shapes, the
        action box, ``step_bucket`` and the number of trees, that each tree is a cover tree, the
        statistics' nodes, cells and counts): a refused state raises ``ValueError`` naming the
        entry and leaves this LCBT as it was. A state without ``step_bucket`` (saved before the
        option existed) is one of ``step_bucket=1``.
        """
        self._install_state(check_lcbt_state(self, state))

    def _install_state(self, state: dict[str, torch.Tensor]) -> None:
        """Installs a state checked by ``check_lcbt_state`` (nothing here raises on its values)."""
        trees = CoverTrees(self.low.double(), self.high.double(), self.num_trees)
        trees._install(state)
        statistics = SparseStatistics(self.num_trees)
        statistics._install(state)
        node_counts = None
        if self._node_counts is not None:
            flat = state["node_counts"].tolist()
            starts = np.cumsum([0, *trees.sizes]).tolist()
            node_counts = [flat[a:b] for a, b in zip(starts[:-1], starts[1:])]
        if self.generator is not None and "generator_state" in state:
            self.generator.set_state(state["generator_state"])
        self.trees, self.statistics = trees, statistics
        self._node_counts = node_counts
        self._episodes = int(state["episodes"])
        self._invalidate()
        self._chosen = [{} for _ in range(self.num_trees)]
        self._hot = [{} for _ in range(self.num_trees)]
        self._root_key = (-1, -1)


# Representative actions of these dtypes are built in numpy (others go through torch).
_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
