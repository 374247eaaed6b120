"""The compiled LCBT engine: chosen as documented, the Python engine's decisions, state and errors."""

import copy
import pickle

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_lcbt import LCBT, envs
from torchrl_lcbt.algorithm import numba_available
from torchrl_lcbt.algorithm.compiled.lcbt import CompiledLCBT

pytestmark = pytest.mark.skipif(not numba_available(), reason="the compiled engine needs numba")


def pair(**kwargs):
    """The same LCBT on both engines."""
    settings = dict(
        low=[-1.0, -1.0],
        high=[1.0, 1.0],
        horizon=4,
        num_cells=7,
        nu1=6.0,
        rho=0.7,
        cell_diameter=0.0,
    )
    settings.update(kwargs)
    return LCBT(**settings, engine="python"), LCBT(**settings, engine="compiled")


def random_episode(generator, lcbt, num_cells, levels=3):
    horizon = lcbt.horizon
    length = int(torch.randint(1, horizon + 1, (1,), generator=generator))
    cells = torch.randint(num_cells, (length,), generator=generator)
    attacked = torch.rand(length, generator=generator) < 0.8
    rewards = torch.randint(levels, (length,), generator=generator).double() / (levels - 1)
    return length, cells, attacked, rewards


def play(stream, reference, others=(), episodes=30, num_cells=7):
    """Random episodes: ``reference`` selects the nodes, it and ``others`` apply each; yields cells."""
    for _ in range(episodes):
        length, cells, attacked, rewards = random_episode(stream, reference, num_cells)
        node, _ = reference.select(torch.arange(length), cells)
        for lcbt in (reference, *others):
            lcbt.update_episode(cells, node, rewards, attacked)
        yield cells


def assert_same_state(expected: LCBT, got: LCBT) -> None:
    first, second = expected.state_dict(), got.state_dict()
    assert first.keys() == second.keys()
    for key in first:
        assert torch.equal(first[key], second[key]), key


def test_compiled_lcbt_is_the_default_engine_where_it_applies():
    """auto builds CompiledLCBT for counts='cell', the Python engine for counts='node' or on request."""
    assert type(LCBT([-1.0], [1.0], horizon=2, num_cells=3, cell_diameter=0.0)) is CompiledLCBT
    assert (
        type(LCBT([-1.0], [1.0], 2, 3, cell_diameter=0.0)) is CompiledLCBT
    )  # positional horizon and num_cells
    assert LCBT([-1.0], [1.0], 2, 3, cell_diameter=0.0).engine == "compiled"
    python = LCBT([-1.0], [1.0], horizon=2, num_cells=3, engine="python", cell_diameter=0.0)
    assert type(python) is LCBT and python.engine == "python"
    assert (
        type(LCBT([-1.0], [1.0], horizon=2, num_cells=3, counts="node", cell_diameter=0.0)) is LCBT
    )
    assert isinstance(LCBT([-1.0], [1.0], horizon=2, num_cells=3, cell_diameter=0.0), LCBT)


def test_compiled_lcbt_without_numba_auto_falls_back_and_compiled_says_what_to_install(
    monkeypatch,
):
    """Without numba, auto builds the Python engine and engine='compiled' names the missing extra."""
    import torchrl_lcbt.algorithm.engine as engine_module

    monkeypatch.setattr(engine_module, "numba_available", lambda: False)
    assert type(LCBT([-1.0], [1.0], horizon=2, num_cells=3, cell_diameter=0.0)) is LCBT
    with pytest.raises(ImportError, match=r"needs numba \(pip install 'torchrl-lcbt\[fast\]'\)"):
        LCBT([-1.0], [1.0], horizon=2, num_cells=3, engine="compiled", cell_diameter=0.0)


def test_compiled_lcbt_rejects_what_it_cannot_do():
    """An unknown engine and engine='compiled' with counts='node' are rejected by name."""
    with pytest.raises(ValueError, match="engine must be one of"):
        LCBT([-1.0], [1.0], horizon=2, num_cells=3, engine="fast", cell_diameter=0.0)
    with pytest.raises(ValueError, match="implements counts='cell' only"):
        LCBT(
            [-1.0],
            [1.0],
            horizon=2,
            num_cells=3,
            counts="node",
            engine="compiled",
            cell_diameter=0.0,
        )
    with pytest.raises(ValueError, match=r"horizon \* num_cells < 2\*\*31"):
        LCBT([-1.0], [1.0], horizon=2, num_cells=2**30, engine="compiled", cell_diameter=0.0)
    assert (
        type(LCBT([-1.0], [1.0], horizon=2, num_cells=2**30, cell_diameter=0.0)) is LCBT
    )  # auto: Python
    with pytest.raises(ValueError, match="horizon"):  # the usual argument checks still apply
        LCBT([-1.0], [1.0], horizon=0, num_cells=3, engine="compiled", cell_diameter=0.0)


@pytest.mark.parametrize("representative", ["center", "uniform"])
def test_compiled_lcbt_long_stream_matches_the_python_engine(representative):
    """2,000 episodes with growth past every initial capacity: same nodes, actions and state.

    Updates alternate between ``update_episode``, ``update`` on a TensorDict of episodes and the
    attack's row path, and selects between one query and batches with repeated pairs.
    """
    generators = [torch.Generator().manual_seed(3) for _ in range(2)]
    python, compiled = pair(num_cells=400, nu1=40.0, representative=representative, horizon=3)
    python.generator, compiled.generator = generators
    stream = torch.Generator().manual_seed(0)
    for block in range(100):
        episodes = []
        for _ in range(20):
            length, cells, attacked, rewards = random_episode(stream, python, 400)
            steps = torch.arange(length)
            if length == 1 or block % 2:
                node_p, action_p = python.select(steps, cells)
                node_c, action_c = compiled.select(steps, cells)
            else:
                node_p, action_p = python.select(steps[:1], cells[:1])
                node_c, action_c = compiled.select(steps[:1], cells[:1])
                node_p = torch.cat([node_p, python.select(steps[1:], cells[1:])[0]])
                node_c = torch.cat([node_c, compiled.select(steps[1:], cells[1:])[0]])
            assert torch.equal(node_p, node_c) and torch.equal(action_p, action_c)
            nodes = torch.where(attacked, node_p, torch.full_like(node_p, -1))
            episodes.append((length, cells, nodes, rewards, attacked))
        if block % 3 == 0:
            for _length, *columns in episodes:
                python.update_episode(*columns)
                compiled.update_episode(*columns)
        else:
            padded = TensorDict(
                {
                    "cell": torch.zeros(20, 3, dtype=torch.long),
                    "node": torch.full((20, 3), -1, dtype=torch.long),
                    "reward": torch.zeros(20, 3, dtype=torch.float64),
                    "attacked": torch.zeros(20, 3, dtype=torch.bool),
                    "mask": torch.zeros(20, 3, dtype=torch.bool),
                },
                batch_size=[20, 3],
            )
            for row, (length, cells, nodes, rewards, attacked) in enumerate(episodes):
                for key, value in zip(
                    ("cell", "node", "reward", "attacked"), (cells, nodes, rewards, attacked)
                ):
                    padded[key][row, :length] = value
                padded["mask"][row, :length] = True
            python.update(padded)
            if block % 3 == 1:
                compiled.update(padded)
            else:
                lengths = padded["mask"].sum(-1).numpy()
                compiled._update_rows(
                    np.arange(20),
                    lengths,
                    *(padded[key].numpy() for key in ("cell", "node", "reward", "attacked")),
                )
    # Past the initial capacities: 64 nodes a tree, 1024 statistics slots.
    assert max(compiled.trees.sizes) > 64 and len(compiled.statistics) > 1024
    assert_same_state(python, compiled)
    every = torch.arange(3).repeat_interleave(400)
    cells = torch.arange(400).repeat(3)
    assert torch.equal(python.select(every, cells)[0], compiled.select(every, cells)[0])


def test_compiled_lcbt_views_and_bounds_follow_the_arrays():
    """trees, statistics, bounds and node_index read after updates equal the Python engine's."""
    python, compiled = pair()
    for cells in play(torch.Generator().manual_seed(1), python, [compiled], episodes=50):
        for step in range(python.horizon):
            assert torch.equal(python.node_index(step), compiled.node_index(step))
            assert python.trees.structure(step) == compiled.trees.structure(step)
            for cell in range(7):
                assert python.statistics.cell_entries(
                    step, cell
                ) == compiled.statistics.cell_entries(step, cell)
        lower_p, upper_p = python.bounds(0, int(cells[0]))
        lower_c, upper_c = compiled.bounds(0, int(cells[0]))
        assert torch.equal(lower_p, lower_c) and torch.equal(upper_p, upper_c)
    assert python.episodes == compiled.episodes == 50
    assert python.num_nodes == compiled.num_nodes
    assert 0 < compiled.nbytes()


def test_compiled_lcbt_state_moves_between_engines_and_survives_pickling():
    """A Python state loaded into the compiled engine (and back, and pickled) continues identically."""
    python, compiled = pair()
    stream = torch.Generator().manual_seed(2)
    for _ in play(stream, python):
        pass
    compiled.load_state_dict(python.state_dict())
    assert_same_state(python, compiled)
    copies = [pickle.loads(pickle.dumps(compiled)), copy.deepcopy(compiled)]
    back = LCBT(
        **dict(low=[-1.0, -1.0], high=[1.0, 1.0], horizon=4, num_cells=7, nu1=6.0, rho=0.7),
        cell_diameter=0.0,
        engine="python",
    )
    back.load_state_dict(compiled.state_dict())
    for _ in range(30):
        length, cells, attacked, rewards = random_episode(stream, python, 7)
        steps = torch.arange(length)
        node, _ = python.select(steps, cells)
        for other in (compiled, back, *copies):
            assert torch.equal(other.select(steps, cells)[0], node)
        for lcbt in (python, compiled, back, *copies):
            lcbt.update_episode(cells, node, rewards, attacked)
    for other in (compiled, back, *copies):
        assert_same_state(python, other)
    with pytest.raises(ValueError, match="the state is for"):
        LCBT(
            [-1.0], [1.0], horizon=4, num_cells=7, engine="compiled", cell_diameter=0.0
        ).load_state_dict(python.state_dict())


BAD_SELECTS = [
    (torch.tensor([0, 4]), torch.tensor([1, 1])),  # step out of range
    (torch.tensor([0]), torch.tensor([7])),  # cell out of range
    (torch.tensor([-1]), torch.tensor([0])),
    (torch.tensor([0.0]), torch.tensor([1])),  # float step
    (torch.tensor([[0]]), torch.tensor([[1]])),  # 2-D
    (torch.tensor([0, 1]), torch.tensor([1])),  # shapes differ
]


@pytest.mark.parametrize("step, cell", BAD_SELECTS)
def test_compiled_lcbt_rejects_bad_queries_as_the_python_engine(step, cell):
    """Bad select inputs raise the Python engine's error type and message."""
    python, compiled = pair()
    with pytest.raises((ValueError, TypeError)) as expected:
        python.select(step, cell)
    with pytest.raises(expected.type, match=None) as got:
        compiled.select(step, cell)
    assert str(got.value) == str(expected.value)


BAD_EPISODES = [
    ([0, 9], [1, 1], [0.0, 0.0], [True, True]),  # cell out of range
    ([0, 1], [1, 5], [0.0, 0.0], [True, True]),  # node 5 is not a node of tree 1 (3 nodes)
    ([0, 1], [1, 1], [0.0, float("nan")], [True, False]),  # NaN reward
    ([0] * 5, [1] * 5, [0.0] * 5, [True] * 5),  # longer than the horizon
]


@pytest.mark.parametrize("cell, node, reward, attacked", BAD_EPISODES)
def test_compiled_lcbt_rejects_bad_episodes_as_the_python_engine(cell, node, reward, attacked):
    """A bad episode raises the Python engine's error and applies nothing, on every update path."""
    python, compiled = pair()
    columns = (
        torch.tensor(cell),
        torch.tensor(node),
        torch.tensor(reward, dtype=torch.float64),
        torch.tensor(attacked),
    )
    with pytest.raises(ValueError) as expected:
        python.update_episode(*columns)
    before = compiled.state_dict()
    with pytest.raises(ValueError) as got:
        compiled.update_episode(*columns)
    assert str(got.value) == str(expected.value)
    with pytest.raises(ValueError) as got:
        compiled._update_lists([cell], [node], [reward], [attacked])
    assert str(got.value) == str(expected.value)
    after = compiled.state_dict()
    assert all(torch.equal(before[key], after[key]) for key in before)


def uniform_policy(seed: int):
    """Uniform actions on [-1, 1]^2 for 8 envs, from one seeded generator."""
    generator = torch.Generator().manual_seed(seed)

    def policy(td):
        return td.set("action", torch.rand(8, 2, generator=generator) * 2 - 1)

    return policy


def test_compiled_lcbt_attack_in_a_batched_env_matches_the_python_engine():
    """LCBTAttack on 8 Vehicle envs: both engines execute the same actions and end in the same state."""
    results = []
    for engine in ("python", "compiled"):
        torch.manual_seed(0)
        env = TransformedEnv(
            envs.make_env("vehicle2d", batch_size=[8], seed=0),
            envs.make_attack("vehicle2d", "lcbt", warmup_episodes=0, engine=engine),
        )
        data = env.rollout(60, uniform_policy(seed=0), break_when_any_done=False)
        results.append((data["next", "attack", "action"], env.transform.lcbt))
    (actions_p, python), (actions_c, compiled) = results
    assert type(python) is LCBT and type(compiled) is CompiledLCBT
    assert compiled.episodes == python.episodes == 48  # 6 episodes of 10 steps in each of 8 envs
    assert torch.equal(actions_p, actions_c)
    assert len(python.statistics) > 0  # the attack replaced actions and updated the trees
    assert_same_state(python, compiled)
