"""The straightforward LCBT the benchmark measures ours against.

It follows ``docs/algorithm.md`` rule for rule, written the obvious way:

- one Python object per tree node (:class:`Node`), linked to its children;
- per node, dense per-cell lists ``T[m]`` and ``Q_hat[m]`` of length ``M`` (the paper's
  ``T^h_(D,I)(k)`` and ``Q_hat^h_(D,I)`` for every state cell);
- every attacked step recomputes ``L`` and ``B`` of every node of the step's tree for the current
  cell, deepest first (Algorithm 1, lines 27-30), then walks the tree (Algorithm 2). docs/algorithm.md's
  correction 2 says bounds must use the ``k`` and node count of the moment they are read, so the
  recomputation is done when the bounds are read, just before the walk; it is the pseudo-code's
  "recompute the whole tree after every step", moved to where it is needed.

It gives the same nodes as :class:`torchrl_lcbt.LCBT` on the same stream (the benchmark checks it):
node ids are per tree, in creation order, the root ``0`` and children two consecutive ids, as there.
Pure Python; no torch. Not part of the library.
"""

from __future__ import annotations

import math

__all__ = ["BaselineLCBT", "Node"]


class Node:
    """One node ``(D, I)`` of an action cover tree with its box and its per-cell statistics."""

    __slots__ = ("id", "depth", "index", "low", "high", "left", "right", "count", "mean", "L", "B")

    def __init__(
        self, node_id: int, depth: int, index: int, low: list[float], high: list[float], cells: int
    ) -> None:
        self.id = node_id
        self.depth = depth
        self.index = index
        self.low = low
        self.high = high
        self.left: Node | None = None
        self.right: Node | None = None
        self.count = [0] * cells  # T, one entry per state cell
        self.mean = [0.0] * cells  # Q_hat, one entry per state cell
        self.L = -math.inf
        self.B = -math.inf


class BaselineLCBT:
    """LCBT with dense per-node, per-cell lists and a whole-tree bound recomputation per decision.

    Args mirror :class:`torchrl_lcbt.LCBT` (``low``/``high`` as lists, ``nu1`` and ``rho`` given).
    """

    def __init__(
        self,
        low: list[float],
        high: list[float],
        horizon: int,
        num_cells: int,
        *,
        nu1: float,
        rho: float,
        delta: float = 0.05,
        lipschitz_state: float = 1.0,
        cell_diameter: float = 0.0,
    ) -> None:
        self.dim = len(low)
        self.horizon = horizon
        self.num_cells = num_cells
        self.nu1, self.rho, self.delta = nu1, rho, delta
        self.state_term = lipschitz_state * cell_diameter
        self.episodes = 0
        self.trees: list[list[Node]] = []
        for _ in range(horizon):
            root = Node(0, 0, 1, list(low), list(high), num_cells)
            self.trees.append([root])
            self._expand(self.trees[-1], root)  # Algorithm 1, line 1
        self.num_nodes = 3 * horizon

    def _expand(self, nodes: list[Node], node: Node) -> None:
        axis = node.depth % self.dim
        middle = (node.low[axis] + node.high[axis]) / 2
        left_high, right_low = list(node.high), list(node.low)
        left_high[axis] = right_low[axis] = middle
        node.left = Node(
            len(nodes), node.depth + 1, 2 * node.index - 1, node.low, left_high, self.num_cells
        )
        node.right = Node(
            len(nodes) + 1, node.depth + 1, 2 * node.index, right_low, node.high, self.num_cells
        )
        nodes += [node.left, node.right]

    def scale(self, step: int) -> float:
        """``beta_h(N) * sqrt(2 N)`` with the current ``k`` and node count."""
        k = max(self.episodes, 1)
        return (self.horizon - step) * math.sqrt(
            math.log(2 * self.num_cells * k * self.num_nodes / self.delta)
        )

    def _recompute(self, step: int, cell: int) -> None:
        """``L`` and ``B`` of every node of tree ``step`` for ``cell``, children before parents."""
        scale = self.scale(step)
        for node in reversed(self.trees[step]):  # children have larger ids than their parents
            count = node.count[cell]
            if count >= 1:
                node.L = (
                    node.mean[cell]
                    - scale / math.sqrt(2.0 * count)
                    - self.state_term
                    - self.nu1 * self.rho**node.depth
                )
            else:
                node.L = -math.inf
            if node.left is None:
                node.B = node.L
            else:
                node.B = max(node.L, min(node.left.B, node.right.B))

    def select(self, step: int, cell: int) -> tuple[int, list[float]]:
        """WorTraverse on tree ``step`` for ``cell``: ``(node id, centre of its box)``."""
        self._recompute(step, cell)
        node = self.trees[step][0]
        while node.left is not None:
            node = node.right if node.left.B > node.right.B else node.left
        return node.id, [(a + b) / 2 for a, b in zip(node.low, node.high)]

    def update_episode(
        self, cells: list[int], nodes: list[int], rewards: list[float], attacked: list[bool]
    ) -> None:
        """Algorithm 1, lines 14-30, with docs/algorithm.md's corrections (Python lists, time order)."""
        self.episodes += 1
        continuation, weight = 0.0, 1.0
        for step in range(len(cells) - 1, -1, -1):
            if attacked[step]:
                cell = cells[step]
                node = self.trees[step][nodes[step]]
                count = node.count[cell] + 1
                node.count[cell] = count
                node.mean[cell] = (1 - 1 / count) * node.mean[cell] + (
                    rewards[step] + continuation * weight
                ) / count
                radius = self.scale(step) / math.sqrt(2.0 * count)
                if node.left is None and self.nu1 * self.rho**node.depth >= radius:
                    self._expand(self.trees[step], node)
                    self.num_nodes += 2
            continuation = rewards[step] + continuation
            weight = (0.0 if attacked[step] else 1.0) * weight


class TensorBaselineLCBT(BaselineLCBT):
    """The baseline behind :class:`torchrl_lcbt.LCBT`'s tensor interface, written the obvious way.

    ``select(step [B], cell [B]) -> (node [B], action [B, d])`` and ``update_episode`` on tensors,
    as a transform would call either implementation, so both pay for tensors in and out.
    """

    def select(self, step, cell):
        import torch

        chosen = [BaselineLCBT.select(self, t, m) for t, m in zip(step.tolist(), cell.tolist())]
        return (
            torch.tensor([node for node, _ in chosen], dtype=torch.long),
            torch.tensor([action for _, action in chosen], dtype=torch.float32),
        )

    def update_episode(self, cell, node, reward, attacked) -> None:
        BaselineLCBT.update_episode(
            self, cell.tolist(), node.tolist(), reward.double().tolist(), attacked.tolist()
        )
