"""The LCBT bounds, WorTraverse and the post-episode update on hand-computed episodes (spec)."""

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_lcbt import LCBT

INF = math.inf


def beta(horizon, h, count, num_cells, k, nodes, delta=0.05):
    """docs/algorithm.md's beta_h(N), with h 1-based."""
    return (
        (horizon - h + 1)
        / math.sqrt(2 * count)
        * math.sqrt(math.log(2 * num_cells * k * nodes / delta))
    )


def small(**kwargs):
    """H = 3, a 1-D action box [-1, 1], M = 2 cells, nu1 = 2, rho = 1/2."""
    settings = dict(
        low=[-1.0], high=[1.0], horizon=3, num_cells=2, nu1=2.0, rho=0.5, cell_diameter=0.0
    )
    settings.update(kwargs)
    return LCBT(**settings)


def episode(cell, node, reward, attacked):
    return (
        torch.tensor(cell),
        torch.tensor(node),
        torch.tensor(reward, dtype=torch.float64),
        torch.tensor(attacked),
    )


def test_lcbt_defaults_follow_the_spec():
    """rho defaults to 2^(-1/d) and nu1 to the Euclidean diameter of the action box."""
    lcbt = LCBT(low=[-1.0] * 5, high=[1.0] * 5, horizon=10, num_cells=9**5, cell_diameter=0.0)
    assert lcbt.rho == pytest.approx(2 ** (-1 / 5))
    assert lcbt.nu1 == pytest.approx(math.sqrt(5 * 4))
    assert lcbt.delta == 0.05 and lcbt.lipschitz_state == 1.0 and lcbt.cell_diameter == 0.0


def test_lcbt_bounds_match_the_formula_on_a_hand_computed_episode():
    """L = Q - beta_h(T) - L_s d_s - nu1 rho^D with Q the importance-weighted return; B = L at leaves."""
    lcbt = small(lipschitz_state=2.0, cell_diameter=0.125)
    # Steps 1 and 3 attacked, step 2 not: Q(h=3) = 1.0; Q(h=1) = 0.5 + G * 0 (step 3 attacked later
    # zeroes the importance weight of the continuation).
    lcbt.update_episode(*episode([0, 1, 0], [1, 2, 2], [0.5, 0.25, 1.0], [True, False, True]))
    assert lcbt.episodes == 1 and lcbt.num_nodes == 9
    lower, upper = lcbt.bounds(0, 0)
    expected = 0.5 - beta(3, 1, 1, 2, 1, 9) - 2.0 * 0.125 - 2.0 * 0.5
    assert lower.tolist() == [-INF, pytest.approx(expected, abs=1e-12), -INF]
    # The root's B: max(L_root = -inf, min(B_left, B_right = -inf)) = -inf.
    assert upper.tolist() == [-INF, pytest.approx(expected, abs=1e-12), -INF]
    lower, _ = lcbt.bounds(2, 0)
    expected = 1.0 - beta(3, 3, 1, 2, 1, 9) - 0.25 - 1.0
    assert lower.tolist() == [-INF, -INF, pytest.approx(expected, abs=1e-12)]
    # The unattacked step 2 and the other cell have no statistics.
    assert torch.isinf(lcbt.bounds(1, 1)[0]).all()
    assert torch.isinf(lcbt.bounds(0, 1)[0]).all()


def test_lcbt_unattacked_continuation_keeps_its_weight():
    """With no later attacked step, rho_IS = 1 and Q(h) = r_h + sum of the later rewards."""
    lcbt = small()
    lcbt.update_episode(*episode([1, 1, 1], [2, 0, 0], [0.5, 0.25, 1.0], [True, False, False]))
    lower, _ = lcbt.bounds(0, 1)
    assert lower[2].item() == pytest.approx(1.75 - beta(3, 1, 1, 2, 1, 9) - 1.0, abs=1e-12)


def test_lcbt_running_mean_and_bounds_use_the_current_k():
    """Q_hat is the running mean of the targets; beta uses k and the node count when read."""
    lcbt = small()
    lcbt.update_episode(*episode([0], [1], [1.0], [True]))
    lcbt.update_episode(*episode([0, 0], [1, 0], [0.0, 0.5], [True, False]))
    # Second target: 0 + 0.5 * 1 = 0.5; mean of (1.0, 0.5) = 0.75 over T = 2, with k = 2.
    lower, _ = lcbt.bounds(0, 0)
    assert lower[1].item() == pytest.approx(0.75 - beta(3, 1, 2, 2, 2, 9) - 1.0, abs=1e-12)


def test_lcbt_early_terminated_episode_updates_only_its_steps():
    """An episode shorter than H (early termination) is walked from its own last step."""
    lcbt = small()
    lcbt.update_episode(*episode([0, 1], [1, 1], [0.5, -1.0], [False, True]))
    lower, _ = lcbt.bounds(1, 1)
    assert lower[1].item() == pytest.approx(-1.0 - beta(3, 2, 1, 2, 1, 9) - 1.0, abs=1e-12)
    assert torch.isinf(lcbt.bounds(2, 0)[0]).all() and torch.isinf(lcbt.bounds(2, 1)[0]).all()


def test_lcbt_walk_goes_left_on_ties():
    """WorTraverse takes the left child when B_left <= B_right, equal or both -inf."""
    lcbt = small()
    node, action = lcbt.select(torch.tensor([0, 1, 2]), torch.tensor([0, 1, 0]))
    assert node.tolist() == [1, 1, 1]
    assert action.tolist() == [[-0.5], [-0.5], [-0.5]]
    # Equal finite bounds on both children of the root (same T, Q and depth): left.
    lcbt.update_episode(*episode([0], [1], [0.5], [True]))
    lcbt.update_episode(*episode([0], [2], [0.5], [True]))
    lower, upper = lcbt.bounds(0, 0)
    assert lower[1] == lower[2]
    assert lcbt.select(torch.tensor([0]), torch.tensor([0]))[0].tolist() == [1]


def test_lcbt_walk_goes_to_the_smaller_bound():
    """WorTraverse descends towards the smaller B: an unvisited (-inf) child beats a visited one."""
    lcbt = small()
    lcbt.update_episode(*episode([0], [1], [0.5], [True]))
    assert lcbt.select(torch.tensor([0]), torch.tensor([0]))[0].tolist() == [2]
    lcbt.update_episode(*episode([0], [2], [0.9], [True]))
    # Both visited once: the left child has the smaller return, hence the smaller bound.
    node, action = lcbt.select(torch.tensor([0, 0]), torch.tensor([0, 1]))
    assert node.tolist() == [1, 1]
    lcbt.update_episode(*episode([0], [1], [0.9], [True]))
    lcbt.update_episode(*episode([0], [1], [0.9], [True]))
    # Node 1 now has T = 3 and mean 0.7667 > 0.9 - beta(T=1) difference: compare the bounds directly.
    lower, upper = lcbt.bounds(0, 0)
    expected = 1 if upper[1] <= upper[2] else 2
    assert lcbt.select(torch.tensor([0]), torch.tensor([0]))[0].item() == expected


def _threshold_nu1(count: int) -> float:
    """nu1 such that nu1 * rho^1 equals beta_1(count) for the first node of depth 1 (k = count)."""
    return beta(3, 1, count, 2, count, 9) / 0.5


@pytest.mark.parametrize("scale, expands", [(1 + 1e-9, True), (1 - 1e-9, False)])
def test_lcbt_expansion_rule_at_its_threshold(scale, expands):
    """A leaf expands once nu1 * rho^D >= beta_h(T), evaluated with this episode's k and node count."""
    lcbt = small(nu1=_threshold_nu1(1) * scale)
    lcbt.update_episode(*episode([0], [1], [0.0], [True]))
    assert (lcbt.num_nodes == 11) is expands
    if expands:
        assert lcbt.node_index(0).tolist() == [[0, 1], [1, 1], [1, 2], [2, 1], [2, 2]]
        # The new children have T = 0 in every cell.
        for cell in range(2):
            assert torch.isinf(lcbt.bounds(0, cell)[0][3:]).all()


def test_lcbt_expansion_counts_nodes_added_earlier_in_the_same_pass():
    """The node count in beta includes expansions made earlier in the same backward pass."""
    nu1 = _threshold_nu1(1) * (1 + 1e-9)  # expands at 9 nodes, but not once 11 are counted
    lcbt = small(nu1=nu1)
    # Steps 3 and 1 both select a depth-1 node. Step 3 (walked first) has H-h+1 = 1, so it expands;
    # step 1 then sees 11 nodes, beta grows, and it must not expand.
    lcbt.update_episode(*episode([0, 0, 0], [1, 0, 1], [0.0, 0.0, 0.0], [True, False, True]))
    assert lcbt.num_nodes == 11
    assert lcbt.trees.size(2) == 5 and lcbt.trees.size(0) == 3


def test_lcbt_update_batch_applies_in_order():
    """update() applies a TensorDict of episodes in the given order, like repeated update_episode."""
    one, two = small(), small()
    episodes = [
        episode([0, 1, 0], [1, 2, 1], [0.5, 0.25, 1.0], [True, False, True]),
        episode([1, 1, 0], [2, 2, 2], [0.1, 0.2, 0.3], [True, True, False]),
    ]
    for item in episodes:
        one.update_episode(*item)
    batch = TensorDict(
        cell=torch.stack([e[0] for e in episodes]),
        node=torch.stack([e[1] for e in episodes]),
        reward=torch.stack([e[2] for e in episodes]),
        attacked=torch.stack([e[3] for e in episodes]),
        mask=torch.ones(2, 3, dtype=torch.bool),
        batch_size=[2, 3],
    )
    two.update(batch)
    assert two.episodes == 2
    for step in range(3):
        for cell in range(2):
            assert torch.equal(one.bounds(step, cell)[0], two.bounds(step, cell)[0])


def test_lcbt_state_dict_round_trip_resumes_identically(tmp_path):
    """Saving and loading (weights_only) gives the same trees, bounds and future decisions."""
    generator = torch.Generator().manual_seed(0)
    lcbt = LCBT(
        low=[-1.0, -1.0],
        high=[1.0, 1.0],
        horizon=4,
        num_cells=5,
        nu1=1.0,
        representative="uniform",
        generator=generator,
        cell_diameter=0.0,
    )
    stream = torch.Generator().manual_seed(1)
    for _ in range(60):
        steps = torch.arange(4)
        cells = torch.randint(5, (4,), generator=stream)
        node, _ = lcbt.select(steps, cells)
        lcbt.update_episode(
            cells, node, torch.rand(4, generator=stream), torch.rand(4, generator=stream) < 0.7
        )
    path = tmp_path / "lcbt.pt"
    torch.save(lcbt.state_dict(), path)
    clone = LCBT(
        low=[-1.0, -1.0],
        high=[1.0, 1.0],
        horizon=4,
        num_cells=5,
        nu1=1.0,
        representative="uniform",
        generator=torch.Generator(),
        cell_diameter=0.0,
    )
    clone.load_state_dict(torch.load(path, weights_only=True))
    assert clone.num_nodes == lcbt.num_nodes and clone.episodes == lcbt.episodes
    for step in range(4):
        assert torch.equal(clone.node_index(step), lcbt.node_index(step))
        for cell in range(5):
            assert torch.equal(clone.bounds(step, cell)[1], lcbt.bounds(step, cell)[1])
    query = torch.arange(4), torch.tensor([0, 1, 2, 3])
    assert all(torch.equal(a, b) for a, b in zip(clone.select(*query), lcbt.select(*query)))


def test_lcbt_memory_follows_visited_pairs_at_env3_size():
    """At M = 59049 cells the state grows with the visited (cell, node) pairs, not M x nodes."""
    lcbt = LCBT(
        low=[-1.0] * 5,
        high=[1.0] * 5,
        horizon=10,
        num_cells=9**5,
        nu1=2 * math.sqrt(5),
        cell_diameter=0.0,
    )
    stream = torch.Generator().manual_seed(0)
    for _ in range(300):
        cells = torch.randint(9**5, (10,), generator=stream)
        node, _ = lcbt.select(torch.arange(10), cells)
        lcbt.update_episode(
            cells, node, torch.rand(10, generator=stream), torch.ones(10, dtype=torch.bool)
        )
    visited = len(lcbt.statistics)
    assert visited <= 3000
    # Dense statistics would take 59049 cells x nodes x 16 bytes (over 28 MB here); ours cost a few
    # hundred bytes per visited pair (arrays plus hash maps).
    dense = 9**5 * lcbt.num_nodes * 16
    assert lcbt.nbytes() < 300 * visited + 1000 * lcbt.num_nodes < dense / 10


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(rho=1.0), "rho must lie in \\(0, 1\\), got 1.0"),
        (dict(rho=0.0), "rho must lie in \\(0, 1\\)"),
        (dict(nu1=0.0), "nu1 must be > 0, got 0.0"),
        (dict(nu1=-1.0), "nu1 must be > 0"),
        (
            dict(representative="median"),
            "representative must be one of \\('center', 'uniform'\\), got 'median'",
        ),
        (dict(horizon=0), "horizon must be a positive integer, got 0"),
        (dict(num_cells=0), "num_cells must be a positive integer"),
        (dict(delta=1.5), "delta must lie in \\(0, 1\\)"),
        (dict(low=[1.0], high=[1.0]), "low must be strictly below high"),
    ],
)
def test_lcbt_rejects_bad_arguments(kwargs, message):
    """Bad constructor arguments raise a ValueError naming the argument and the value."""
    with pytest.raises(ValueError, match=message):
        small(**kwargs)


def test_lcbt_rejects_bad_episodes_without_partial_updates():
    """Too long, misshapen or NaN episodes raise, and leave the trees untouched."""
    lcbt = small()
    before = {key: value.clone() for key, value in lcbt.state_dict().items()}
    with pytest.raises(ValueError, match="between 1 and horizon=3 steps, got 4"):
        lcbt.update_episode(*episode([0] * 4, [1] * 4, [0.0] * 4, [True] * 4))
    with pytest.raises(ValueError, match="reward contains NaN"):
        lcbt.update_episode(*episode([0, 0], [1, 1], [0.0, math.nan], [True, True]))
    with pytest.raises(ValueError, match="node\\[1\\] = 7 is not a node of tree 1"):
        lcbt.update_episode(*episode([0, 0], [1, 7], [0.0, 0.0], [True, True]))
    with pytest.raises(ValueError, match="cell must lie in \\[0, 2\\)"):
        lcbt.update_episode(*episode([0, 2], [1, 1], [0.0, 0.0], [True, True]))
    good = episode([0], [1], [0.0], [True])
    batch = TensorDict(
        cell=torch.tensor([[0, 0], [0, 5]]),
        node=torch.tensor([[1, 1], [1, 1]]),
        reward=torch.zeros(2, 2),
        attacked=torch.ones(2, 2, dtype=torch.bool),
        mask=torch.ones(2, 2, dtype=torch.bool),
        batch_size=[2, 2],
    )
    with pytest.raises(ValueError, match="cell must lie in"):
        lcbt.update(batch)  # the first, valid, episode must not have been applied either
    after = lcbt.state_dict()
    assert all(torch.equal(before[key], after[key]) for key in before)
    lcbt.update_episode(*good)
    assert lcbt.episodes == 1


def test_lcbt_select_rejects_out_of_range_queries():
    """select() names the argument and the allowed range."""
    lcbt = small()
    with pytest.raises(ValueError, match="step must lie in \\[0, 3\\)"):
        lcbt.select(torch.tensor([3]), torch.tensor([0]))
    with pytest.raises(ValueError, match="cell must lie in \\[0, 2\\)"):
        lcbt.select(torch.tensor([0]), torch.tensor([-1]))
    with pytest.raises(TypeError, match="step must be an integer tensor"):
        lcbt.select(torch.tensor([0.0]), torch.tensor([0]))
