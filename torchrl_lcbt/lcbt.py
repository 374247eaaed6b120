"""LCBT: Lower Confidence Bound Trees over the action space (Algorithms 1 and 2 of the paper).

This module is environment-agnostic and pure torch. It implements ``../shared/spec/lcbt-algorithm.md``:
the bounds, WorTraverse and the post-episode update with the spec's two corrections.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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
from torchrl_lcbt.cover_tree import CoverTrees
from torchrl_lcbt.statistics import SparseStatistics

__all__ = ["LCBT"]

_REPRESENTATIVES = ("center", "uniform")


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
    ) -> None:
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
        self.trees = CoverTrees(low.double(), high.double(), self.horizon)
        self.statistics = SparseStatistics(self.horizon)
        self._episodes = 0
        self._cache: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None] = [
            None
        ] * self.horizon
        self._chosen: dict[tuple[int, int], int] = {}
        self._size_terms: list[float] = []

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
        k = max(self._episodes, 1)
        log_term = math.log(2 * self.num_cells * k * self.num_nodes / self.delta)
        return (self.horizon - step) * math.sqrt(log_term)

    def size_term(self, depth: int) -> float:
        """``nu1 * rho**D``, the node-size term of the bound (computed once per depth)."""
        while len(self._size_terms) <= depth:
            self._size_terms.append(self.nu1 * self.rho ** len(self._size_terms))
        return self._size_terms[depth]

    def _compute_bounds(self, step: int, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.trees.size(step)
        lower = torch.full((cells.shape[0], size), -math.inf, dtype=torch.float64)
        row, node, count, mean = self.statistics.rows(step, cells)
        if row.numel():
            depth = self.trees.depth(step)[node]
            self.size_term(self.trees.max_depth(step))
            size = torch.tensor(self._size_terms, dtype=torch.float64)[depth]
            lower[row, node] = (
                mean
                - self.confidence_scale(step) / torch.sqrt(2.0 * count.double())
                - self.lipschitz_state * self.cell_diameter
                - size
            )
        upper = lower.clone()
        left = self.trees.left(step)
        for parents in self.trees.levels(step):  # deepest internal nodes first
            children = left[parents]
            upper[:, parents] = torch.maximum(
                lower[:, parents], torch.minimum(upper[:, children], upper[:, children + 1])
            )
        return lower, upper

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
        self._cache = [None] * self.horizon
        self._chosen.clear()

    def _select_one(self, step: int, cell: int) -> int:
        """WorTraverse for one (step, cell) in plain Python, over the visited nodes and their ancestors.

        Outside that closure every ``B`` is ``-inf`` (no statistics below), so only the closure is
        evaluated: the cost follows the cell's visited nodes, not the tree size. Same arithmetic, in
        the same order, as :meth:`_compute_bounds`.
        """
        chosen = self._chosen.get((step, cell))
        if chosen is not None:
            return chosen
        left, depth, parent = self.trees.structure(step)
        entries = self.statistics.cell_entries(step, cell)
        upper: dict[int, float] = {}
        if entries:
            scale = self.confidence_scale(step)
            state_term = self.lipschitz_state * self.cell_diameter
            lower = {
                node: mean
                - scale / math.sqrt(2.0 * count)
                - state_term
                - self.size_term(depth[node])
                for node, (count, mean) in entries.items()
            }
            closure: set[int] = set()
            for node in entries:
                while node >= 0 and node not in closure:
                    closure.add(node)
                    node = parent[node]
            for node in sorted(closure, reverse=True):  # children have larger ids than parents
                child = left[node]
                own = lower.get(node, -math.inf)
                if child < 0:
                    upper[node] = own
                else:
                    below = min(upper.get(child, -math.inf), upper.get(child + 1, -math.inf))
                    upper[node] = max(own, below)
        node = 0
        while left[node] >= 0:
            child = left[node]
            right_smaller = upper.get(child, -math.inf) > upper.get(child + 1, -math.inf)
            node = child + 1 if right_smaller else child
        self._chosen[(step, cell)] = node
        return node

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

    def select(self, step: torch.Tensor, cell: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Selects the worst node for each ``(step, cell)`` pair (WorTraverse).

        Args:
            step: LongTensor ``[B]`` of 0-based step indices.
            cell: LongTensor ``[B]`` of state cells.

        Returns:
            ``(node, action)``: node ids ``[B]`` (in their tree's id order) and the nodes'
            representative actions ``[B, d]`` (dtype of ``low``).
        """
        step = self._check_long("step", step, self.horizon)
        cell = self._check_long("cell", cell, self.num_cells)
        if cell.shape != step.shape:
            raise ValueError(
                f"step and cell must have the same shape, got {tuple(step.shape)} and "
                f"{tuple(cell.shape)}"
            )
        if step.shape[0] <= _SCALAR_QUERIES:
            return self._select_few(step.tolist(), cell.tolist())
        node = torch.empty_like(step)
        action = torch.empty(step.shape[0], self.dim, dtype=self.low.dtype)
        for tree_step in torch.unique(step).tolist():
            mask = step == tree_step
            cells, inverse = torch.unique(cell[mask], return_inverse=True)
            _, upper = self._cached_bounds(tree_step, cells)
            chosen = self._walk(tree_step, upper)[inverse]
            node[mask] = chosen
            action[mask] = self._representative(tree_step, chosen)
        return node, action

    def _select_few(self, steps: list[int], cells: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        nodes = [self._select_one(t, m) for t, m in zip(steps, cells)]
        boxes = [self.trees.py_boxes(t, n) for t, n in zip(steps, nodes)]
        if self.representative == "center":
            action = torch.tensor(
                [[(a + b) / 2 for a, b in zip(low, high)] for low, high in boxes],
                dtype=torch.float64,
            )
        else:
            low = torch.tensor([box[0] for box in boxes], dtype=torch.float64)
            high = torch.tensor([box[1] for box in boxes], dtype=torch.float64)
            noise = torch.rand(low.shape, dtype=low.dtype, generator=self.generator)
            action = low + (high - low) * noise
        return torch.tensor(nodes, dtype=torch.long), action.reshape(-1, self.dim).to(
            self.low.dtype
        )

    def _representative(self, step: int, node: torch.Tensor) -> torch.Tensor:
        low, high = self.trees.boxes(step, node)
        if self.representative == "center":
            return ((low + high) / 2).to(self.low.dtype)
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
        continuation = 0.0  # G: sum of the rewards after step h
        weight = 1.0  # rho_IS: product of the importance weights after step h
        for step in range(len(cells) - 1, -1, -1):
            if attacked[step]:
                cell, node = cells[step], nodes[step]
                count, mean = self.statistics.get(step, cell, node)
                count += 1
                mean = (1 - 1 / count) * mean + (rewards[step] + continuation * weight) / count
                self.statistics.set(step, cell, node, count, mean)
                # Expansion rule, evaluated with this episode's k and the current node count.
                depth = self.trees.depth_of(step, node)
                radius = self.confidence_scale(step) / math.sqrt(2.0 * count)
                if self.trees.is_leaf(step, node) and self.size_term(depth) >= radius:
                    self.trees.expand(step, node)
            # Correction 1: G and rho_IS advance at every step, attacked or not.
            continuation = rewards[step] + continuation
            weight = (0.0 if attacked[step] else 1.0) * weight

    # ------------------------------------------------------------------ checks
    def _check_step_int(self, step: int) -> int:
        step = int(step)
        if not 0 <= step < self.horizon:
            raise ValueError(f"step must lie in [0, {self.horizon}), got {step}")
        return step

    @staticmethod
    def _check_long(name: str, value: torch.Tensor, bound: int) -> torch.Tensor:
        value = torch.as_tensor(value)
        if value.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8):
            raise TypeError(f"{name} must be an integer tensor, got dtype {value.dtype}")
        value = value.long().reshape(-1) if value.ndim == 0 else value.long()
        if value.ndim != 1:
            raise ValueError(f"{name} must have shape [B], got {tuple(value.shape)}")
        if value.numel() <= _SCALAR_QUERIES:
            bad = any(not 0 <= v < bound for v in value.tolist())
        else:
            bad = bool(value.min() < 0) or bool(value.max() >= bound)
        if bad:
            raise ValueError(f"{name} must lie in [0, {bound}), got values {value.tolist()}")
        return value

    def _check_episode(self, cell, node, reward, attacked):
        columns = {}
        for name, value in (
            ("cell", cell),
            ("node", node),
            ("reward", reward),
            ("attacked", attacked),
        ):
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
        cells = columns["cell"].tolist()
        nodes = columns["node"].tolist()
        rewards = columns["reward"].double().tolist()
        flags = columns["attacked"].bool().tolist()
        if any(math.isnan(r) for r in rewards):
            raise ValueError(f"reward contains NaN: {rewards}")
        if min(cells) < 0 or max(cells) >= self.num_cells:
            raise ValueError(f"cell must lie in [0, {self.num_cells}), got values {cells}")
        for step, (selected, hit) in enumerate(zip(nodes, flags)):
            if hit and not 0 <= selected < self.trees.size(step):
                raise ValueError(
                    f"node[{step}] = {selected} is not a node of tree {step} "
                    f"(it has {self.trees.size(step)} nodes)"
                )
        return cells, nodes, rewards, flags

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The whole state (trees, statistics, ``k``, RNG) as tensors, loadable with ``weights_only``."""
        state = {
            "episodes": torch.tensor(self._episodes, dtype=torch.long),
            "shape": torch.tensor([self.horizon, self.num_cells, self.dim], dtype=torch.long),
            **self.trees.state_dict(),
            **self.statistics.state_dict(),
        }
        if self.generator is not None:
            state["generator_state"] = self.generator.get_state()
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        expected = [self.horizon, self.num_cells, self.dim]
        if state["shape"].tolist() != expected:
            raise ValueError(
                f"state_dict is for (horizon, num_cells, action dim) = {state['shape'].tolist()}, "
                f"this LCBT has {expected}"
            )
        self.trees.load_state_dict(state)
        self.statistics.load_state_dict(state)
        self._episodes = int(state["episodes"])
        if self.generator is not None and "generator_state" in state:
            self.generator.set_state(state["generator_state"])
        self._invalidate()


_EPISODE_KEYS = ("cell", "node", "reward", "attacked")
# Up to this many queries, select() walks each in plain Python (cheaper than the tensor path's fixed
# cost); larger batches use the vectorised path. Both give the same nodes (tested).
_SCALAR_QUERIES = 8
