"""The post-episode update (Algorithm 1, lines 14-30): statistics, importance weights, expansion.

The update half of :class:`~torchrl_lcbt.LCBT`, as a mixin, with the checks of an episode's
columns. Every episode of a call is checked before any is applied, so a refused call changes nothing.
The two corrections to the paper's pseudo-code are described in ``docs/algorithm.md``, "Update".
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_lcbt.algorithm.statistics import _NODE_BITS

__all__ = ["EpisodeUpdates"]

_EPISODE_KEYS = ("cell", "node", "reward", "attacked")


class EpisodeUpdates:
    """``update_episode``, ``update`` and their checks; mixed into :class:`~torchrl_lcbt.LCBT`."""

    def update_episode(
        self,
        cell: torch.Tensor,
        node: torch.Tensor,
        reward: torch.Tensor,
        attacked: torch.Tensor,
    ) -> None:
        """Applies one finished episode (Algorithm 1, lines 14-30, with docs/algorithm.md's corrections).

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
        tree_of, widths = self._tree_of, self._widths
        sizes = self._size_terms
        node_counts = self._node_counts
        continuation = 0.0  # G: sum of the rewards after step h
        weight = 1.0  # rho_IS: product of the importance weights after step h
        for step in range(len(cells) - 1, -1, -1):
            reward = rewards[step]
            if attacked[step]:
                cell, node = cells[step], nodes[step]
                # The step's own value (its real reward and continuation) goes into the tree of
                # its block (step_bucket; the tree of the step itself by default).
                tree = tree_of[step]
                # SparseStatistics.increment, inlined (same arithmetic): T += 1 and the running
                # mean Q_hat <- (1 - 1/T) Q_hat + value / T (docs/algorithm.md, "Update").
                value = reward + continuation * weight
                tree_stats = statistics._trees[tree]
                key = (cell << _NODE_BITS) | node
                slot = tree_stats.slot.get(key)
                if node_counts is not None:
                    # counts="node": T is the node's (all cells); Q_hat of this cell moves by 1/T.
                    count = node_counts[tree][node] + 1
                    node_counts[tree][node] = count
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
                chosen[tree].pop(cell, None)  # this pair's bounds moved: its cached choice goes
                left, depth, parent = trees.structure(tree)
                interval = hot[tree].get(cell)
                if interval is not None:
                    interval.touch(node, parent)
                # Expansion rule, evaluated with this episode's k and the current node count (and
                # the tree's width factor, that of its block's first step).
                if left[node] < 0:
                    radius = widths[tree] * root / math.sqrt(2.0 * count)
                    node_depth = depth[node]
                    size = (
                        sizes[node_depth] if node_depth < len(sizes) else self.size_term(node_depth)
                    )
                    if size >= radius:
                        trees.expand(tree, node)  # cached choices descend from it (_select_one)
                        if node_counts is not None:
                            node_counts[tree].extend((0, 0))
                        root = self._log_root()  # the node count moved
            # Correction 1: G and rho_IS advance at every step, attacked or not.
            continuation = reward + continuation
            weight = (0.0 if attacked[step] else 1.0) * weight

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
        """The value checks of one episode given as Python lists (returns them unchanged).

        Rewards must be finite, and so must the sum of their absolute values: then every return
        ``G``, every importance-weighted value and every running mean is finite (docs/algorithm.md,
        "Update"), so the statistics never hold NaN (``inf * 0`` is NaN) or an infinity.
        """
        total = sum(map(abs, rewards))
        if total - total != 0.0:  # NaN or inf (finite values give exactly 0)
            _refuse_rewards(rewards)
        if min(cells) < 0 or max(cells) >= self.num_cells:
            raise ValueError(f"cell must lie in [0, {self.num_cells}), got values {cells}")
        sizes = self._tree_sizes()
        if self.step_bucket != 1:  # the size of each step's tree
            sizes = [sizes[tree] for tree in self._tree_of[: len(nodes)]]
        if not all(0 <= n < size for n, size, hit in zip(nodes, sizes, flags) if hit):
            for step, (selected, hit) in enumerate(zip(nodes, flags)):
                if hit and not 0 <= selected < sizes[step]:
                    raise ValueError(
                        f"node[{step}] = {selected} is not a node of tree "
                        f"{self._tree_of[step]} (it has {sizes[step]} nodes)"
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


def _refuse_rewards(rewards: list[float]) -> None:
    """Raises the error for an episode whose rewards are not all finite or whose sum overflows."""
    if any(reward != reward for reward in rewards):  # NaN: the only value != itself
        raise ValueError(f"reward contains NaN: {rewards}")
    if any(math.isinf(reward) for reward in rewards):
        raise ValueError(
            f"reward contains inf: {rewards}; LCBT needs finite rewards (an infinite return would "
            "turn the running means Q_hat into NaN)"
        )
    raise ValueError(
        f"the absolute rewards of an episode sum to more than float64 holds: {rewards}; "
        "scale the rewards down"
    )
