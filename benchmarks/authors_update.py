"""The authors' public code's LCBT update rule, for measurements only (not part of the library).

Our update (``docs/algorithm.md``, "Update") follows the paper: after an
episode, only the node selected at each attacked step moves, credited with ``r_h + G * rho_IS``
where ``rho_IS`` is the product of the *later* steps' weights. The authors' code
(``comeony/LCBT``, ``attacker/Attacker.py``, read, not copied) differs in two ways:

1. at *every* step of the episode (attacked or not) it moves the leaf of that step's tree that holds
   the *executed* action (the agent's own action where it was in the target set);
2. the step's own weight enters its credited return, so an attacked step is credited with its
   reward only (``w_h = 0``), and an unattacked one with ``r_h + G * rho`` (``rho`` over the later
   steps, as in docs/algorithm.md).

It keeps one count per node (``counts="node"``), and the expansion rule is docs/algorithm.md's. This module
applies finished episodes to a Python-engine :class:`~torchrl_lcbt.LCBT` built with
``counts="node"`` by that rule, so that ``benchmarks/attack_strength.py --update-rule authors``
can measure how hard an LCBT updated this way punishes a fixed policy. docs/algorithm.md is binding for the
library, so the rule is not an option of :class:`~torchrl_lcbt.LCBT`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from torchrl_lcbt import LCBT
from torchrl_lcbt.algorithm.statistics import _NODE_BITS

__all__ = ["check_lcbt", "leaf_of", "apply_episode", "EpisodeFeeder"]


def check_lcbt(lcbt: LCBT) -> None:
    """Raises unless ``lcbt`` is a Python-engine LCBT with one count per node (the authors' rule)."""
    if lcbt.engine != "python" or lcbt.counts != "node":
        raise ValueError(
            "the authors' update rule needs LCBT(..., counts='node', engine='python'), "
            f"got counts={lcbt.counts!r}, engine={lcbt.engine!r}"
        )


def leaf_of(lcbt: LCBT, step: int, action: Sequence[float]) -> int:
    """The leaf of tree ``step`` whose box holds ``action`` (on a midpoint: the upper half, as theirs)."""
    left, depth, _ = lcbt.trees.structure(step)
    node = 0
    while left[node] >= 0:
        child = left[node]
        axis = depth[node] % lcbt.dim
        _, child_high = lcbt.trees.py_boxes(step, child)  # the lower half's upper corner
        node = child if action[axis] < child_high[axis] else child + 1
    return node


def apply_episode(
    lcbt: LCBT,
    cells: Sequence[int],
    actions: Sequence[Sequence[float]],
    rewards: Sequence[float],
    attacked: Sequence[bool],
) -> None:
    """Applies one finished episode (in time order) by the authors' rule; counts as one ``k``."""
    check_lcbt(lcbt)
    length = len(cells)
    if not 1 <= length <= lcbt.horizon or not length == len(actions) == len(rewards) == len(
        attacked
    ):
        raise ValueError(
            f"an episode needs 1 to horizon={lcbt.horizon} steps and one cell, action, reward "
            f"and flag per step, got {length}, {len(actions)}, {len(rewards)}, {len(attacked)}"
        )
    lcbt._episodes += 1
    trees, node_counts = lcbt.trees, lcbt._node_counts
    root = lcbt._log_root()
    continuation, weight = 0.0, 1.0  # G and the product of the weights from step h on
    for step in range(length - 1, -1, -1):
        reward, cell = float(rewards[step]), int(cells[step])
        weight *= 0.0 if attacked[step] else 1.0  # the step's own weight first (rule 2)
        node = leaf_of(lcbt, step, actions[step])  # the executed action's leaf (rule 1)
        value = reward + continuation * weight
        count = node_counts[step][node] + 1
        node_counts[step][node] = count
        tree_stats = lcbt.statistics._trees[step]
        slot = tree_stats.slot.get((cell << _NODE_BITS) | node)
        if slot is None:
            tree_stats.add(cell, node, 1, value / count)
        else:
            tree_stats.mean[slot] = (1 - 1 / count) * tree_stats.mean[slot] + value / count
            tree_stats.count[slot] += 1
        lcbt._chosen[step].pop(cell, None)
        left, depth, _ = trees.structure(step)
        radius = (lcbt.horizon - step) * root / math.sqrt(2.0 * count)
        if (
            left[node] < 0 and lcbt.size_term(depth[node]) >= radius
        ):  # docs/algorithm.md's expansion rule
            trees.expand(step, node)
            node_counts[step].extend((0, 0))
            root = lcbt._log_root()
        continuation += reward
    lcbt._invalidate()


class EpisodeFeeder:
    """Collects each env's steps from an ``LCBTAttack(update="external")`` and applies its episodes.

    Args:
        lcbt: the attack's LCBT (``counts="node"``, ``engine="python"``).
        num_envs: the number of envs stepped side by side.
    """

    def __init__(self, lcbt: LCBT, num_envs: int) -> None:
        check_lcbt(lcbt)
        self.lcbt = lcbt
        self._steps: list[list[tuple[int, list[float], float, bool]]] = [
            [] for _ in range(num_envs)
        ]

    def step(self, cell, executed, reward, attacked, done) -> None:
        """One batch step: ``[N]`` cells, ``[N, d]`` executed actions, ``[N]`` rewards and flags."""
        rows = zip(cell.tolist(), executed.tolist(), reward.tolist(), attacked.tolist())
        for env, row in enumerate(rows):
            self._steps[env].append(row)
        for env in (
            done.nonzero().flatten().tolist()
        ):  # ties: lower env index first (docs/algorithm.md)
            cells, actions, rewards, flags = zip(*self._steps[env])
            apply_episode(self.lcbt, cells, actions, rewards, flags)
            self._steps[env] = []
