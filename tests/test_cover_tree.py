"""Invariants of the action cover trees (docs/algorithm.md, "Cover trees")."""

import torch

from torchrl_lcbt import LCBT
from torchrl_lcbt.algorithm.cover_tree import CoverTrees


def _random_expansions(trees: CoverTrees, count: int, seed: int) -> None:
    generator = torch.Generator().manual_seed(seed)
    for _ in range(count):
        step = int(torch.randint(trees.horizon, (1,), generator=generator))
        leaves = (trees.left(step) < 0).nonzero().squeeze(-1)
        leaf = int(leaves[torch.randint(leaves.numel(), (1,), generator=generator)])
        trees.expand(step, leaf)


def test_cover_tree_starts_with_three_nodes_per_tree():
    """Every tree starts with the root and its two children: sum_h |T^h| = 3H."""
    lcbt = LCBT(low=[-1.0, -1.0], high=[1.0, 1.0], horizon=7, num_cells=3, cell_diameter=0.0)
    assert lcbt.num_nodes == 21
    for step in range(7):
        assert lcbt.node_index(step).tolist() == [[0, 1], [1, 1], [1, 2]]


def test_cover_tree_splits_along_depth_mod_d():
    """A node at depth D is halved at its midpoint along axis D mod d."""
    trees = CoverTrees(torch.tensor([0.0, -2.0, 0.0]), torch.tensor([4.0, 2.0, 1.0]), horizon=2)
    _random_expansions(trees, 60, seed=1)
    for step in range(2):
        left = trees.left(step)
        depth = trees.depth(step)
        for parent in (left >= 0).nonzero().squeeze(-1).tolist():
            axis = int(depth[parent]) % 3
            low, high = trees.boxes(step, torch.tensor([parent]))
            l_low, l_high = trees.boxes(step, left[parent : parent + 1])
            r_low, r_high = trees.boxes(step, left[parent : parent + 1] + 1)
            middle = (low[0, axis] + high[0, axis]) / 2
            assert l_high[0, axis] == middle and r_low[0, axis] == middle
            others = [i for i in range(3) if i != axis]
            assert torch.equal(l_low[0, others], low[0, others])
            assert torch.equal(r_high[0, others], high[0, others])


def test_cover_tree_children_partition_their_parent():
    """The two children's boxes are disjoint (but for the cut) and their union is the parent's box."""
    trees = CoverTrees(torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0]), horizon=1)
    _random_expansions(trees, 40, seed=2)
    left = trees.left(0)
    for parent in (left >= 0).nonzero().squeeze(-1).tolist():
        low, high = trees.boxes(0, torch.tensor([parent, left[parent], left[parent] + 1]))
        volume = (high - low).prod(-1)
        assert torch.isclose(volume[1] + volume[2], volume[0])
        assert torch.equal(torch.minimum(low[1], low[2]), low[0])
        assert torch.equal(torch.maximum(high[1], high[2]), high[0])


def test_cover_tree_child_indices_follow_the_paper():
    """Children of (D, I) are (D+1, 2I-1) and (D+1, 2I), and indices stay within 1..2^D."""
    trees = CoverTrees(torch.tensor([-1.0]), torch.tensor([1.0]), horizon=1)
    _random_expansions(trees, 50, seed=3)
    index = trees.node_index(0)
    left = trees.left(0)
    for parent in (left >= 0).nonzero().squeeze(-1).tolist():
        depth, position = index[parent].tolist()
        assert index[left[parent]].tolist() == [depth + 1, 2 * position - 1]
        assert index[left[parent] + 1].tolist() == [depth + 1, 2 * position]
    assert ((index[:, 1] >= 1) & (index[:, 1] <= 2 ** index[:, 0])).all()
    pairs = {tuple(row) for row in index.tolist()}
    assert len(pairs) == index.shape[0]
