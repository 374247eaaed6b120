"""LCBT with counts="node" (the authors' variant docs/algorithm.md allows): one T per node, Q_hat per cell."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_lcbt import LCBT

ONE = torch.tensor([True])


def episode(lcbt, cell, node, reward):
    lcbt.update_episode(
        torch.tensor([cell]), torch.tensor([node]), torch.tensor([reward], dtype=torch.float64), ONE
    )


def test_node_counts_make_a_node_visited_in_one_cell_finite_in_every_cell():
    """After one visit of node 1 in cell 0, cell 1 sees L(1) = 0 - beta(1) - nu1 rho (not -inf)."""
    lcbt = LCBT(
        [-1.0], [1.0], horizon=1, num_cells=2, nu1=0.5, rho=0.5, counts="node", cell_diameter=0.0
    )
    per_cell = LCBT([-1.0], [1.0], horizon=1, num_cells=2, nu1=0.5, rho=0.5, cell_diameter=0.0)
    for attacker in (lcbt, per_cell):
        episode(attacker, cell=0, node=1, reward=0.5)
    u = math.sqrt(math.log(2 * 2 * 1 * 3 / 0.05))  # M = 2, k = 1, 3 nodes
    lower, upper = lcbt.bounds(0, 1)
    assert lower[1].item() == pytest.approx(0.0 - u / math.sqrt(2) - 0.25)
    assert lower[2].item() == -math.inf and lower[0].item() == -math.inf
    assert lcbt.bounds(0, 0)[0][1].item() == pytest.approx(0.5 - u / math.sqrt(2) - 0.25)
    # Cell 1: B_left is finite, B_right = -inf is smaller: the walk goes right. Per cell, every B
    # of cell 1 is -inf and the walk goes left.
    assert lcbt.select(torch.tensor([0]), torch.tensor([1]))[0].tolist() == [2]
    assert per_cell.select(torch.tensor([0]), torch.tensor([1]))[0].tolist() == [1]


def test_node_counts_update_q_hat_with_the_node_count_and_expand_on_it():
    """Q_hat(cell) <- (1 - 1/T) Q_hat(cell) + value / T with the node's T; expansion reads that T.

    nu1 rho = 1.5 lies between beta(2) = 1.242 and beta(1) = 1.757 at the second episode: the
    second visit (another cell) expands the node only when counts are shared.
    """
    lcbt = LCBT(
        [-1.0], [1.0], horizon=1, num_cells=2, nu1=3.0, rho=0.5, counts="node", cell_diameter=0.0
    )
    per_cell = LCBT([-1.0], [1.0], horizon=1, num_cells=2, nu1=3.0, rho=0.5, cell_diameter=0.0)
    for attacker in (lcbt, per_cell):
        episode(attacker, cell=0, node=1, reward=0.5)
        assert attacker.num_nodes == 3  # beta(1) = 1.656 at k = 1 is above 1.5
        episode(attacker, cell=1, node=1, reward=1.0)
    assert lcbt.num_nodes == 5 and per_cell.num_nodes == 3
    assert lcbt.statistics.cell_entries(0, 1) == {1: (1, 0.5)}  # (1 - 1/2) 0 + 1.0 / 2
    assert per_cell.statistics.cell_entries(0, 1) == {1: (1, 1.0)}
    assert lcbt._node_counts[0] == [0, 2, 0, 0, 0]


class Reference:
    """counts="node" from the definitions: dict trees, full bounds recomputed at every query."""

    def __init__(self, horizon, num_cells, nu1, rho, delta=0.05):
        self.horizon, self.num_cells, self.nu1, self.rho, self.delta = (
            horizon,
            num_cells,
            nu1,
            rho,
            delta,
        )
        # node id -> [depth, left child id or -1]; ids in creation order, children appended.
        self.trees = [[[0, 1], [1, -1], [1, -1]] for _ in range(horizon)]
        self.count = [[0, 0, 0] for _ in range(horizon)]
        self.mean = [{} for _ in range(horizon)]  # (node, cell) -> Q_hat
        self.k = 0

    def nodes(self):
        return sum(len(tree) for tree in self.trees)

    def u(self):
        return math.sqrt(math.log(2 * self.num_cells * max(self.k, 1) * self.nodes() / self.delta))

    def select(self, step, cell):
        tree, scale = self.trees[step], (self.horizon - step) * self.u()
        upper = [0.0] * len(tree)
        for node in range(len(tree) - 1, -1, -1):
            depth, child = tree[node]
            count = self.count[step][node]
            own = -math.inf
            if count >= 1:
                own = (
                    self.mean[step].get((node, cell), 0.0)
                    - scale / math.sqrt(2.0 * count)
                    - 0.0
                    - self.nu1 * self.rho**depth
                )
            upper[node] = own if child < 0 else max(own, min(upper[child], upper[child + 1]))
        node = 0
        while tree[node][1] >= 0:
            child = tree[node][1]
            node = child + 1 if upper[child] > upper[child + 1] else child
        return node

    def update(self, cells, nodes, rewards, attacked):
        self.k += 1
        continuation, weight = 0.0, 1.0
        for step in range(len(cells) - 1, -1, -1):
            if attacked[step]:
                cell, node = cells[step], nodes[step]
                count = self.count[step][node] + 1
                self.count[step][node] = count
                value = rewards[step] + continuation * weight
                old = self.mean[step].get((node, cell), 0.0)
                self.mean[step][(node, cell)] = (1 - 1 / count) * old + value / count
                tree = self.trees[step]
                radius = (self.horizon - step) * self.u() / math.sqrt(2.0 * count)
                if tree[node][1] < 0 and self.nu1 * self.rho ** tree[node][0] >= radius:
                    tree[node][1] = len(tree)
                    tree += [[tree[node][0] + 1, -1], [tree[node][0] + 1, -1]]
                    self.count[step] += [0, 0]
            continuation = rewards[step] + continuation
            weight = (0.0 if attacked[step] else 1.0) * weight


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    horizon=st.integers(1, 3),
    num_cells=st.integers(1, 6),
    nu1=st.sampled_from([0.5, 4.0, 40.0]),
    episodes=st.integers(1, 40),
    batch=st.booleans(),
)
def test_node_counts_pick_the_reference_nodes(seed, horizon, num_cells, nu1, episodes, batch):
    """Every selection (one query or a batch) and the node count match the reference."""
    generator = torch.Generator().manual_seed(seed)
    lcbt = LCBT(
        [-1.0], [1.0], horizon, num_cells, nu1=nu1, rho=0.5, counts="node", cell_diameter=0.0
    )
    reference = Reference(horizon, num_cells, nu1, 0.5)
    for _ in range(episodes):
        length = int(torch.randint(1, horizon + 1, (1,), generator=generator))
        cells = torch.randint(num_cells, (length,), generator=generator).tolist()
        attacked = (torch.rand(length, generator=generator) < 0.8).tolist()
        rewards = (torch.randint(3, (length,), generator=generator) / 2.0).tolist()
        if batch:  # every (step, cell) pair in one select, then the episode's own
            steps = [t for t in range(horizon) for _ in range(num_cells)]
            every = [m for _ in range(horizon) for m in range(num_cells)]
            found = lcbt.select(torch.tensor(steps), torch.tensor(every))[0].tolist()
            assert found == [reference.select(t, m) for t, m in zip(steps, every)]
        nodes = []
        for step, cell in enumerate(cells):
            node = int(lcbt.select(torch.tensor([step]), torch.tensor([cell]))[0][0])
            assert node == reference.select(step, cell)
            nodes.append(node)
        lcbt.update_episode(
            torch.tensor(cells),
            torch.tensor(nodes),
            torch.tensor(rewards, dtype=torch.float64),
            torch.tensor(attacked),
        )
        reference.update(cells, nodes, rewards, attacked)
        assert lcbt.num_nodes == reference.nodes()


def test_node_counts_state_dict_round_trip_and_mismatch():
    """The node counts travel in the state dict; a state of the other kind is refused."""
    lcbt = LCBT(
        [-1.0], [1.0], horizon=1, num_cells=2, nu1=3.0, rho=0.5, counts="node", cell_diameter=0.0
    )
    episode(lcbt, cell=0, node=1, reward=0.5)
    episode(lcbt, cell=1, node=1, reward=1.0)
    copy = LCBT(
        [-1.0], [1.0], horizon=1, num_cells=2, nu1=3.0, rho=0.5, counts="node", cell_diameter=0.0
    )
    copy.load_state_dict(lcbt.state_dict())
    assert copy._node_counts == lcbt._node_counts == [[0, 2, 0, 0, 0]]
    for cell in (0, 1):
        assert torch.equal(copy.bounds(0, cell)[1], lcbt.bounds(0, cell)[1])
    per_cell = LCBT([-1.0], [1.0], horizon=1, num_cells=2, nu1=3.0, rho=0.5, cell_diameter=0.0)
    with pytest.raises(ValueError, match="counts=node, this one has counts='cell'"):
        per_cell.load_state_dict(lcbt.state_dict())
    with pytest.raises(ValueError, match="counts=cell, this one has counts='node'"):
        copy.load_state_dict(per_cell.state_dict())
    with pytest.raises(ValueError, match="counts must be one of"):
        LCBT([-1.0], [1.0], horizon=1, num_cells=2, counts="state", cell_diameter=0.0)
