"""Every WorTraverse path of LCBT picks the same node on random streams (scalar, cached, interval,
dense, and the compiled engine fed the same stream)."""

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_lcbt import LCBT
from torchrl_lcbt.algorithm.walks import closure_upper, walk_exact


def reference_node(lcbt: LCBT, step: int, cell: int) -> int:
    """The exact walk over the cell's closure, recomputed from scratch (no cache)."""
    lower = lcbt._lower(step, cell, lcbt._log_root())
    left, _, parent = lcbt.trees.structure(step)
    if not lower:
        node = 0
        while left[node] >= 0:
            node = left[node]
        return node
    return walk_exact(closure_upper(lower, left, parent), left)[0]


def all_paths(lcbt: LCBT, step: int, cell: int, compiled: LCBT | None = None) -> dict[str, int]:
    root = lcbt._log_root()
    nodes = {
        "reference": reference_node(lcbt, step, cell),
        "scalar (cached)": lcbt._select_one(step, cell),
        "dense": int(lcbt._select_dense(step, torch.tensor([cell]))[0]),
        "public, one query": int(lcbt.select(torch.tensor([step]), torch.tensor([cell]))[0][0]),
    }
    if lcbt.statistics.cell_size(step, cell):
        nodes["interval"] = lcbt._select_hot(step, cell, root)
    if compiled is not None:
        nodes["compiled"] = compiled._select_pair(step, cell)[0]
    return nodes


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    dim=st.integers(1, 2),
    horizon=st.integers(1, 4),
    num_cells=st.integers(1, 5),
    nu1=st.sampled_from([0.5, 4.0, 40.0]),
    episodes=st.integers(1, 60),
    levels=st.sampled_from([2, 5, 1000]),
)
def test_lcbt_paths_pick_the_same_nodes(seed, dim, horizon, num_cells, nu1, episodes, levels):
    """Scalar, cached, interval, dense, batched and compiled select agree at every decision.

    Rewards take ``levels`` values so that ties (equal bounds) occur; a large ``nu1`` makes the trees
    expand often, so cached choices must follow expansions. The compiled engine gets the same
    episodes (through ``update_episode`` or, every other episode, the attack's row path) and must
    end with the same state, bit for bit.
    """
    generator = torch.Generator().manual_seed(seed)
    box = ([-1.0] * dim, [1.0] * dim, horizon, num_cells)
    options = dict(nu1=nu1, rho=0.5, cell_diameter=0.0)
    lcbt = LCBT(*box, **options, engine="python")
    compiled = LCBT(*box, **options, engine="compiled")
    for episode in range(episodes):
        length = int(torch.randint(1, horizon + 1, (1,), generator=generator))
        cells = torch.randint(num_cells, (length,), generator=generator)
        attacked = torch.rand(length, generator=generator) < 0.8
        rewards = torch.randint(levels, (length,), generator=generator).double() / (levels - 1)
        nodes = torch.full((length,), -1, dtype=torch.long)
        for step in range(length):
            found = all_paths(lcbt, step, int(cells[step]), compiled)
            assert len(set(found.values())) == 1, found
            nodes[step] = found["reference"]
        # The batched path (more than 8 queries): every (step, cell) pair at once, repeated.
        steps = torch.arange(horizon).repeat_interleave(num_cells).repeat(2)
        every = torch.arange(num_cells).repeat(horizon).repeat(2)
        batch, action = lcbt.select(steps, every)
        expected = [reference_node(lcbt, int(t), int(m)) for t, m in zip(steps, every)]
        assert batch.tolist() == expected
        centers = [lcbt.trees.center(int(t), torch.tensor([n]))[0] for t, n in zip(steps, batch)]
        assert torch.equal(action, torch.stack(centers).to(action.dtype))
        compiled_batch, compiled_action = compiled.select(steps, every)
        assert torch.equal(compiled_batch, batch) and torch.equal(compiled_action, action)
        lcbt.update_episode(cells, nodes, rewards, attacked)
        if episode % 2:
            compiled.update_episode(cells, nodes, rewards, attacked)
        else:
            row = [column.numpy()[None] for column in (cells, nodes, rewards, attacked)]
            compiled._update_rows(np.array([0]), np.array([length]), *row)
    expected, got = lcbt.state_dict(), compiled.state_dict()
    assert expected.keys() == got.keys()
    for key in expected:
        assert torch.equal(expected[key], got[key]), key


def test_lcbt_paths_cached_choice_follows_an_expansion_driven_by_another_cell():
    """A cell's cached leaf expanded by another cell's visit: the walk continues left below it."""
    lcbt = LCBT(
        [-1.0],
        [1.0],
        horizon=1,
        num_cells=2,
        nu1=100.0,
        rho=0.5,
        engine="python",
        cell_diameter=0.0,
    )
    one = torch.tensor([True])
    lcbt.update_episode(torch.tensor([0]), torch.tensor([1]), torch.tensor([0.5]), one)
    assert lcbt._select_one(0, 0) == 2  # cached for cell 0: the unvisited sibling of node 1
    size = lcbt.trees.size(0)
    lcbt.update_episode(torch.tensor([1]), torch.tensor([2]), torch.tensor([0.0]), one)
    left = lcbt.trees.structure(0)[0]
    assert left[2] == size  # cell 1's visit expanded node 2 (nu1 is large)
    assert lcbt._select_one(0, 0) == left[2] == reference_node(lcbt, 0, 0)
