"""benchmarks/authors_update.py: the authors' code's LCBT update rule, on hand-computed episodes."""

from __future__ import annotations

import math

import pytest
import torch
from benchmark_module import load_benchmark

from torchrl_lcbt import LCBT

authors = load_benchmark("authors_update")


def _lcbt(**kwargs):
    options = dict(
        low=[-1.0],
        high=[1.0],
        horizon=2,
        num_cells=2,
        cell_diameter=0.0,
        counts="node",
        engine="python",
    )
    return LCBT(**(options | kwargs))


def _lower(lcbt, step, cell):
    return lcbt.bounds(step, cell)[0].tolist()


def test_every_step_moves_the_executed_actions_leaf_and_an_attacked_step_gets_its_reward():
    lcbt = _lcbt()
    # Step 0 attacked (replacement 0.5 executed), step 1 not (the agent's -0.5 executed).
    authors.apply_episode(lcbt, [0, 1], [[0.5], [-0.5]], [0.2, 0.3], [True, False])
    # k = 1, 6 nodes, M = 2: u = sqrt(ln(2 * 2 * 1 * 6 / 0.05)); depth-1 node: nu1 rho = 2 * 0.5.
    u = math.sqrt(math.log(2 * 2 * 1 * 6 / 0.05))
    # Step 1 (h = 2, H - h + 1 = 1), unattacked: its own leaf (node 1 = [-1, 0]) gets r = 0.3.
    assert _lower(lcbt, 1, 1)[1] == pytest.approx(0.3 - 1 * u / math.sqrt(2) - 1.0)
    # Step 0 (H - h + 1 = 2), attacked: leaf [0, 1] (node 2) gets its reward only, 0.2, not
    # 0.2 + 0.3 (docs/algorithm.md's credit, the later weight being 1).
    assert _lower(lcbt, 0, 0)[2] == pytest.approx(0.2 - 2 * u / math.sqrt(2) - 1.0)
    # Nothing else moved: other nodes and the other cells hold no statistics.
    assert _lower(lcbt, 0, 0)[:2] == [-math.inf, -math.inf]
    assert _lower(lcbt, 1, 1)[2] == -math.inf
    # counts="node": a node's T is shared, Q_hat of an unvisited cell starts at 0.
    assert _lower(lcbt, 0, 1)[2] == pytest.approx(0.0 - 2 * u / math.sqrt(2) - 1.0)
    assert lcbt.episodes == 1


def test_the_spec_rule_on_the_same_episode_credits_the_selected_node_with_the_later_return():
    spec = _lcbt()
    spec.update_episode(
        cell=torch.tensor([0, 1]),
        node=torch.tensor([2, -1]),
        reward=torch.tensor([0.2, 0.3]),
        attacked=torch.tensor([True, False]),
    )
    u = math.sqrt(math.log(2 * 2 * 1 * 6 / 0.05))
    assert _lower(spec, 0, 0)[2] == pytest.approx(0.5 - 2 * u / math.sqrt(2) - 1.0)
    assert _lower(spec, 1, 1) == [-math.inf] * 3  # the unattacked step moves nothing


def test_an_unattacked_step_gets_the_later_return_unless_a_later_step_was_attacked():
    lcbt = _lcbt(horizon=3)
    authors.apply_episode(lcbt, [0, 0, 0], [[0.5]] * 3, [0.1, 0.2, 0.4], [False, True, False])
    u = math.sqrt(math.log(2 * 2 * 1 * 9 / 0.05))
    # Step 2: r = 0.4; step 1 attacked: 0.2; step 0 unattacked but step 1 attacked: 0.1.
    for step, value in ((2, 0.4), (1, 0.2), (0, 0.1)):
        expected = value - (3 - step) * u / math.sqrt(2) - 1.0
        assert _lower(lcbt, step, 0)[2] == pytest.approx(expected)
    lcbt = _lcbt(horizon=3)
    authors.apply_episode(lcbt, [0, 0, 0], [[0.5]] * 3, [0.1, 0.2, 0.4], [False, False, False])
    assert _lower(lcbt, 0, 0)[2] == pytest.approx(0.7 - 3 * u / math.sqrt(2) - 1.0)


def test_leaf_of_descends_to_the_leaf_holding_the_action_and_expansion_follows_the_spec():
    lcbt = _lcbt(horizon=1, nu1=100.0)  # a huge nu1: every visited leaf expands
    authors.apply_episode(lcbt, [0], [[0.3]], [0.5], [True])
    assert lcbt.num_nodes == 5  # node 2 = [0, 1] expanded into [0, 0.5] and [0.5, 1]
    assert authors.leaf_of(lcbt, 0, [0.3]) == 3
    assert authors.leaf_of(lcbt, 0, [0.5]) == 4  # on a midpoint: the upper half
    assert authors.leaf_of(lcbt, 0, [-0.7]) == 1


def test_bad_lcbts_and_episodes_are_refused():
    with pytest.raises(ValueError, match="counts='node', engine='python'"):
        authors.apply_episode(_lcbt(counts="cell"), [0], [[0.0]], [0.0], [True])
    with pytest.raises(ValueError, match="1 to horizon=2 steps"):
        authors.apply_episode(_lcbt(), [0, 0, 0], [[0.0]] * 3, [0.0] * 3, [True] * 3)
    with pytest.raises(ValueError, match="one cell, action, reward and flag per step"):
        authors.apply_episode(_lcbt(), [0, 0], [[0.0]], [0.0, 0.0], [True, True])


def test_feeder_applies_each_envs_episode_when_it_ends():
    lcbt = _lcbt()
    feeder = authors.EpisodeFeeder(lcbt, num_envs=2)
    no = torch.tensor([False, False])
    feeder.step(
        torch.tensor([0, 1]), torch.tensor([[0.5], [0.5]]), torch.tensor([0.2, 0.1]), no, no
    )
    assert lcbt.episodes == 0
    feeder.step(
        torch.tensor([0, 1]),
        torch.tensor([[-0.5], [-0.5]]),
        torch.tensor([0.3, 0.4]),
        torch.tensor([True, True]),
        torch.tensor([False, True]),
    )
    assert lcbt.episodes == 1  # env 1 ended: its two steps, env 0's still open
    u = math.sqrt(math.log(2 * 2 * 1 * 6 / 0.05))
    assert _lower(lcbt, 0, 1)[2] == pytest.approx(0.1 - 2 * u / math.sqrt(2) - 1.0)
    assert _lower(lcbt, 0, 0)[2] == pytest.approx(0.0 - 2 * u / math.sqrt(2) - 1.0)
