"""LCBT with its trees and statistics in flat arrays, selected and updated by compiled kernels.

:class:`CompiledLCBT` is what ``LCBT(..., engine="compiled")`` (and ``engine="auto"`` where numba is
installed) builds. It takes the decisions of the Python engine bit for bit (same arithmetic in the same
order, :mod:`.kernels`) at a fraction of the cost: a select walks the cell's visited closure in
compiled code, an update runs the whole backward pass of each episode there, and a batch of queries or
of finished episodes is one call. Everything else of :class:`~torchrl_lcbt.LCBT` (``bounds``,
``state_dict``, the ``trees`` and ``statistics`` views) reads the same state: the two views are
rebuilt from the arrays when read after an update (for inspection; the attack never reads them).
"""

from __future__ import annotations

import numpy as np
import torch

from torchrl_lcbt.algorithm.compiled import kernels
from torchrl_lcbt.algorithm.compiled import state as compiled_state
from torchrl_lcbt.algorithm.cover_tree import CoverTrees
from torchrl_lcbt.algorithm.engine import COMPILED_PAIRS
from torchrl_lcbt.algorithm.lcbt import LCBT
from torchrl_lcbt.algorithm.selection import _one_query
from torchrl_lcbt.algorithm.statistics import SparseStatistics

__all__ = ["CompiledLCBT"]

_FIRST_ROW = np.zeros(1, dtype=np.int64)


class CompiledLCBT(LCBT):
    """:class:`~torchrl_lcbt.LCBT` on arrays and compiled kernels (``counts="cell"``,
    ``confidence_width=1`` and ``step_bucket=1`` only: one tree per step).

    Takes the arguments of :class:`~torchrl_lcbt.LCBT`. Build it with ``LCBT(..., engine="compiled")``.

    Examples:
        >>> import torch
        >>> from torchrl_lcbt import LCBT
        >>> lcbt = LCBT([-1.0], [1.0], 2, 4, cell_diameter=0.0, engine="compiled")
        >>> type(lcbt).__name__, lcbt.num_nodes
        ('CompiledLCBT', 6)
        >>> lcbt.update_episode(
        ...     cell=torch.tensor([2, 3]),
        ...     node=torch.tensor([1, 1]),
        ...     reward=torch.tensor([0.5, 1.0]),
        ...     attacked=torch.tensor([True, True]),
        ... )
        >>> lcbt.select(torch.tensor([0, 0]), torch.tensor([2, 1]))[0].tolist()
        [2, 1]
    """

    engine = "compiled"

    def __init__(self, *args, **kwargs) -> None:
        # Before LCBT.__init__: it sets ``_episodes``, ``trees`` and ``statistics`` (properties here).
        # k, node count, slots, table entries, walk stamp (see .kernels).
        self._counters = np.zeros(5, dtype=np.int64)
        self._version = 0
        self._views: dict[str, tuple[int, object]] = {}
        counts = kwargs.get("counts", "cell")  # keyword-only in LCBT
        if counts != "cell":
            raise ValueError(
                f"engine='compiled' implements counts='cell' only, got counts={counts!r} "
                "(use engine='python')"
            )
        width = kwargs.get("confidence_width", 1.0)
        if width != 1.0:
            raise ValueError(
                f"engine='compiled' implements confidence_width=1 only, got {width!r} "
                "(use engine='python')"
            )
        bucket = kwargs.get("step_bucket", 1)
        if bucket != 1:
            raise ValueError(
                f"engine='compiled' implements step_bucket=1 only (one tree per step), got "
                f"{bucket!r} (use engine='python')"
            )
        kwargs["engine"] = "compiled"
        super().__init__(*args, **kwargs)
        if self.horizon * self.num_cells >= COMPILED_PAIRS:
            raise ValueError(
                f"engine='compiled' takes horizon * num_cells < 2**31, got {self.horizon} * "
                f"{self.num_cells} (use engine='python')"
            )
        self._allocate(nodes=64, slots=1024)
        self._reset_trees()

    # ------------------------------------------------------------------ state arrays
    def _allocate(self, nodes: int, slots: int) -> None:
        """Empty state arrays (layout: :mod:`torchrl_lcbt.algorithm.compiled.kernels`)."""
        horizon = self.horizon
        self._tree, self._boxes = self._new_tree(nodes)
        self._meta = np.zeros((3, horizon), dtype=np.int64)
        self._slots = np.zeros((slots, 4), dtype=np.int64)
        self._mean = np.zeros(slots, dtype=np.float64)
        self._table = np.full((4 * slots, 2), kernels.EMPTY, dtype=np.int64)
        self._scratch(nodes)
        self._sizes = self._size_table(kernels.SIZE_TERMS)
        self._no_actions = np.empty((0, self.dim), dtype=np.float64)
        self._one_query = (np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64))
        # Centres written by the select kernel in the action dtype (float32 and float64).
        self._np_centers = self.representative == "center" and self._np_dtype is not None

    def _new_tree(self, nodes: int) -> tuple[np.ndarray, np.ndarray]:
        """Empty ``tree [4, H, nodes]`` (no children, no parent, ``I = 1``) and ``boxes``."""
        tree = np.zeros((4, self.horizon, nodes), dtype=np.int64)
        tree[kernels.LEFT] = -1
        tree[kernels.PARENT] = -1
        tree[kernels.INDEX] = 1
        return tree, np.zeros((3, self.horizon, nodes, self.dim), dtype=np.float64)

    def _size_table(self, depths: int) -> np.ndarray:
        """``nu1 rho^D`` for ``D < depths``, as :meth:`LCBT.size_term` computes them."""
        return np.array([self.size_term(depth) for depth in range(depths)])

    def _state(self) -> tuple[np.ndarray, ...]:
        """The arrays every kernel entry point reads, in their order (:data:`.kernels._STATE`)."""
        return (
            self._sizes,
            self._tree,
            self._boxes,
            self._meta,
            self._table,
            self._slots,
            self._mean,
        )

    def _scratch(self, nodes: int) -> None:
        self._scratch_int = np.zeros((3, nodes), dtype=np.int64)
        self._scratch_float = np.zeros((2, nodes), dtype=np.float64)

    def _reset_trees(self) -> None:
        """Every tree: the root (the action box) and its two children (Algorithm 1, line 1)."""
        low, high = self.low.double().numpy(), self.high.double().numpy()
        boxes = self._boxes
        boxes[kernels.LOW, :, 0], boxes[kernels.HIGH, :, 0] = low, high
        boxes[kernels.CENTER, :, 0] = (low + high) / 2
        self._meta[kernels.SIZE] = 1
        for step in range(self.horizon):
            kernels.expand(step, 0, self._tree, self._boxes, self._meta)
        self._counters[kernels.NODES] = 3 * self.horizon

    def _make_room(self, episodes: int = 1) -> None:
        """Room for at least one more episode (what ``apply_episodes`` checks).

        Every array at least doubles (amortised O(1) per entry). The slots and the hash table,
        which grow with every attacked step, take room for all ``episodes`` still to apply at
        once (the worst case: a new slot and two table entries per step), so that a batch of
        ended episodes grows them once rather than at every doubling it crosses. (Growing the
        table fourfold, to rehash less, measured slower: the cost of growth is mostly the first
        touch of the fresh memory, which a larger table only increases.)
        """
        nodes = self._tree.shape[2]
        if int(self._meta[kernels.SIZE].max()) + 2 > nodes:
            capacity = 2 * nodes
            tree, boxes = self._new_tree(capacity)
            tree[:, :, :nodes] = self._tree
            boxes[:, :, :nodes] = self._boxes
            self._tree, self._boxes = tree, boxes
            self._scratch(capacity)
        slots, used = self._slots.shape[0], int(self._counters[kernels.SLOTS])
        if used + self.horizon > slots:
            capacity = max(2 * slots, used + self.horizon * episodes)
            grown = np.zeros((capacity, 4), dtype=np.int64)
            grown[:used] = self._slots[:used]
            mean = np.zeros(capacity, dtype=np.float64)
            mean[:used] = self._mean[:used]
            self._slots, self._mean = grown, mean
        # At most two new table entries per step (a slot and its pair's list head); the table is
        # kept at most half full.
        entries = int(self._counters[kernels.ENTRIES])
        if 2 * (entries + 2 * self.horizon) > self._table.shape[0]:
            needed = 2 * (entries + 2 * self.horizon * episodes)
            capacity = max(2 * self._table.shape[0], 1 << (needed - 1).bit_length())
            table = np.full((capacity, 2), kernels.EMPTY, dtype=np.int64)
            kernels.rehash(self._table, table)
            self._table = table
        deepest = int(self._meta[kernels.MAX_DEPTH].max()) + 2
        if deepest >= self._sizes.shape[0]:
            self._sizes = self._size_table(2 * deepest)

    # ------------------------------------------------------------------ LCBT's state, from the arrays
    @property
    def _episodes(self) -> int:
        return int(self._counters[kernels.EPISODES])

    @_episodes.setter
    def _episodes(self, value: int) -> None:
        self._counters[kernels.EPISODES] = value

    @property
    def num_nodes(self) -> int:
        """``sum_h |T^h|``, the total node count over the ``H`` trees."""
        return int(self._counters[kernels.NODES])

    @property
    def trees(self) -> CoverTrees:
        """The trees as a :class:`~torchrl_lcbt.algorithm.cover_tree.CoverTrees` (rebuilt after updates)."""
        return self._view("trees", self._build_trees)

    @trees.setter
    def trees(self, value: CoverTrees) -> None:  # LCBT.__init__; the arrays are the state
        self._views.pop("trees", None)

    @property
    def statistics(self) -> SparseStatistics:
        """The statistics as a :class:`~torchrl_lcbt.algorithm.statistics.SparseStatistics` (rebuilt after updates)."""
        return self._view("statistics", self._build_statistics)

    @statistics.setter
    def statistics(self, value: SparseStatistics) -> None:
        self._views.pop("statistics", None)

    def _view(self, name: str, build):
        cached = self._views.get(name)
        if cached is None or cached[0] != self._version:
            cached = self._views[name] = (self._version, build())
        return cached[1]

    def _build_trees(self) -> CoverTrees:
        trees = CoverTrees(self.low.double(), self.high.double(), self.horizon)
        trees.load_state_dict(self._tree_state())
        return trees

    def _build_statistics(self) -> SparseStatistics:
        statistics = SparseStatistics(self.horizon)
        statistics.load_state_dict(self._statistics_state())
        return statistics

    def _tree_sizes(self) -> list[int]:
        return self._meta[kernels.SIZE].tolist()

    def _invalidate(self) -> None:
        self._version += 1
        super()._invalidate()

    def node_index(self, step: int) -> torch.Tensor:
        step = self._check_step_int(step)
        size = int(self._meta[kernels.SIZE, step])
        tree = self._tree[:, step, :size]
        return torch.from_numpy(np.stack([tree[kernels.DEPTH], tree[kernels.INDEX]], axis=-1))

    def nbytes(self) -> int:
        """Bytes of the state arrays (trees, statistics, hash table and scratch)."""
        return sum(value.nbytes for value in vars(self).values() if isinstance(value, np.ndarray))

    # ------------------------------------------------------------------ select
    def select(self, step: torch.Tensor, cell: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Selects the worst node for each ``(step, cell)`` pair (as :meth:`LCBT.select`)."""
        if _one_query(step, cell):
            # One query (a single env's step): two ints into the one-query buffers (``item`` costs a
            # third of ``numpy``); out-of-range values raise the usual errors below.
            steps, cells = self._one_query
            steps[0], cells[0] = step.item(), cell.item()
            nodes, actions = self._select_arrays(steps, cells, step, cell)
            return torch.from_numpy(nodes), actions
        if (
            type(step) is torch.Tensor
            and type(cell) is torch.Tensor
            and step.dtype == torch.int64
            and cell.dtype == torch.int64
            and step.ndim == 1
            and step.shape == cell.shape
            and step.is_cpu
            and cell.is_cpu
        ):
            steps, cells = step.numpy(), cell.numpy()
        else:
            steps = np.array(self._check_long("step", step, self.horizon), dtype=np.int64)
            cells = np.array(self._check_long("cell", cell, self.num_cells), dtype=np.int64)
            if len(cells) != len(steps):
                raise ValueError(
                    f"step and cell must have the same shape, got {tuple(step.shape)} and "
                    f"{tuple(cell.shape)}"
                )
        nodes, actions = self._select_arrays(steps, cells, step, cell)
        return torch.from_numpy(nodes), actions

    def _select_pair(self, step: int, cell: int) -> tuple[int, torch.Tensor]:
        steps, cells = self._one_query
        steps[0], cells[0] = step, cell
        nodes, actions = self._select_arrays(steps, cells, step, cell)
        return nodes.item(), actions

    def _select_arrays(self, steps, cells, step, cell) -> tuple[np.ndarray, torch.Tensor]:
        """``(nodes, actions)`` of the queries (``step``, ``cell``: the caller's, for errors)."""
        nodes, actions = self._select_raw(steps, cells, step, cell)
        if actions is not None:
            return nodes, torch.from_numpy(actions)
        return nodes, self._actions_np(steps, nodes)

    def _select_raw(self, steps, cells, step, cell) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`_select_arrays` with the actions as the numpy array the kernel wrote (in the
        dtype of ``low``), or ``None`` where the kernel writes none (``representative="uniform"``
        or a dtype it does not take: :meth:`_actions_np` computes them then)."""
        queries = steps.shape[0]
        nodes = np.empty(queries, dtype=np.int64)
        centers = self._np_centers
        actions = np.empty((queries, self.dim), self._np_dtype) if centers else self._no_actions
        bad = kernels.select(
            steps,
            cells,
            nodes,
            actions,
            self.horizon,
            self.num_cells,
            self.delta,
            self._state_term,
            *self._state(),
            self._scratch_int,
            self._scratch_float,
            self._counters,
        )
        if bad >= 0:  # raises the usual errors
            self._check_long("step", torch.as_tensor(step).reshape(-1), self.horizon)
            self._check_long("cell", torch.as_tensor(cell).reshape(-1), self.num_cells)
        return nodes, (actions if centers else None)

    def _actions_np(self, steps: np.ndarray, nodes: np.ndarray) -> torch.Tensor:
        """The representative actions ``[B, d]`` (dtype of ``low``), as :meth:`LCBT._actions`."""
        if self.representative == "center":
            return torch.from_numpy(self._boxes[kernels.CENTER, steps, nodes]).to(self.low.dtype)
        low = torch.from_numpy(self._boxes[kernels.LOW, steps, nodes])
        high = torch.from_numpy(self._boxes[kernels.HIGH, steps, nodes])
        noise = torch.rand(low.shape, dtype=low.dtype, generator=self.generator)
        return (low + (high - low) * noise).to(self.low.dtype)

    def _actions(self, steps, nodes, node=None) -> torch.Tensor:
        return self._actions_np(
            np.asarray(steps, dtype=np.int64), np.asarray(nodes, dtype=np.int64)
        )

    # ------------------------------------------------------------------ update
    def update_episode(self, cell, node, reward, attacked) -> None:
        columns = (cell, node, reward, attacked)
        if all(
            type(column) is torch.Tensor
            and column.ndim == 1
            and column.is_cpu
            and not column.requires_grad
            for column in columns
        ) and (
            cell.dtype == node.dtype == torch.int64
            and reward.dtype == torch.float64
            and attacked.dtype == torch.bool
            and cell.shape == node.shape == reward.shape == attacked.shape
        ):
            # Tensors of the expected types: read in place, checked by the kernel.
            self._update_rows(
                _FIRST_ROW,
                np.array([cell.shape[0]], dtype=np.int64),
                *(column.numpy()[None] for column in columns),
            )
            return
        super().update_episode(cell, node, reward, attacked)  # converts, checks, then _apply

    def _apply(self, cells, nodes, rewards, attacked) -> None:
        """One checked episode given as lists (LCBT.update_episode and LCBT.update)."""
        columns = (
            np.array([cells], dtype=np.int64),
            np.array([nodes], dtype=np.int64),
            np.array([rewards], dtype=np.float64),
            np.array([attacked], dtype=np.bool_),
        )
        self._apply_rows(_FIRST_ROW, np.array([len(cells)], dtype=np.int64), *columns)

    def _update_lists(self, cells, nodes, rewards, attacked) -> None:
        if not cells:
            return
        lengths = [len(row) for row in cells]
        if not 1 <= min(lengths) <= max(lengths) <= self.horizon:
            super()._update_lists(cells, nodes, rewards, attacked)  # raises the usual error
        columns = []
        for rows, dtype, fill in (
            (cells, np.int64, 0),
            (nodes, np.int64, -1),
            (rewards, np.float64, 0.0),
            (attacked, np.bool_, False),
        ):
            column = np.full((len(rows), max(lengths)), fill, dtype=dtype)
            for position, row in enumerate(rows):
                column[position, : len(row)] = row
            columns.append(column)
        self._update_rows(np.arange(len(cells), dtype=np.int64), np.array(lengths), *columns)

    def _update_rows(self, rows, lengths, cells, nodes, rewards, attacked) -> None:
        if rows.shape[0]:
            self._apply_rows(rows, lengths, cells, nodes, rewards, attacked)
            self._invalidate()

    def _apply_rows(self, rows, lengths, cells, nodes, rewards, attacked) -> None:
        """Checks every episode (raising LCBT's errors), then applies them, growing the arrays."""
        bad = kernels.check_episodes(
            rows, lengths, cells, nodes, rewards, attacked, self.horizon, self.num_cells, self._meta
        )
        if bad >= 0:
            row, length = int(rows[bad]), int(lengths[bad])
            if not 1 <= length <= self.horizon:
                raise ValueError(
                    f"an episode must have between 1 and horizon={self.horizon} steps, got {length}"
                )
            self._check_lists(
                *(column[row, :length].tolist() for column in (cells, nodes, rewards, attacked))
            )
            raise AssertionError(
                "check_episodes and LCBT._check_lists disagree"
            )  # pragma: no cover
        position, episodes = 0, rows.shape[0]
        while True:
            position = kernels.apply_episodes(
                position,
                rows,
                lengths,
                cells,
                nodes,
                rewards,
                attacked,
                self.horizon,
                self.num_cells,
                self.delta,
                *self._state(),
                self._counters,
            )
            if position == episodes:
                return
            self._make_room(episodes - position)

    # ------------------------------------------------------------------ persistence
    def _tree_state(self) -> dict[str, torch.Tensor]:
        return compiled_state.tree_state(self)

    def _statistics_state(self) -> dict[str, torch.Tensor]:
        return compiled_state.statistics_state(self)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The whole state as tensors: the keys and values of the Python engine's."""
        state = {
            "episodes": torch.tensor(self._episodes, dtype=torch.long),
            "shape": torch.tensor([self.horizon, self.num_cells, self.dim], dtype=torch.long),
            "step_bucket": torch.tensor(1, dtype=torch.long),
            **self._tree_state(),
            **self._statistics_state(),
        }
        if self.generator is not None:
            state["generator_state"] = self.generator.get_state()
        return state

    def _install_state(self, state: dict[str, torch.Tensor]) -> None:
        """Installs a state checked by ``check_lcbt_state`` into fresh arrays.

        The arrays are replaced, not written in place (``load_arrays`` allocates new ones), so an
        error here (out of memory) puts the previous arrays back: the state is never half loaded.
        """
        saved, counters = dict(self.__dict__), self._counters.copy()
        try:
            compiled_state.load_arrays(self, state)
            if self.generator is not None and "generator_state" in state:
                self.generator.set_state(state["generator_state"])
        except BaseException:
            self.__dict__.clear()
            self.__dict__.update(saved)
            self._counters[:] = counters
            raise
        self._invalidate()
        self._root_key = (-1, -1)
