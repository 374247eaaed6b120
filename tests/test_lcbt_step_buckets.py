"""LCBT's step_bucket option: one tree per block of B steps (docs/algorithm.md, "Partition")."""

import json
import math

import pytest
import torch
from drift_env import DriftEnv
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_lcbt import LCBT, LCBTAttack
from torchrl_lcbt.algorithm import numba_available

INF = math.inf


def u(num_cells, k, nodes, delta=0.05):
    """``sqrt(ln(2 M k sum|T| / delta))``, the log root of every bound."""
    return math.sqrt(math.log(2 * num_cells * k * nodes / delta))


def build(horizon=4, step_bucket=2, **kwargs):
    """A 1-D action box [-1, 1], M = 2 cells, nu1 = 2, rho = 1/2 (size term 1 at depth 1)."""
    settings = dict(
        low=[-1.0],
        high=[1.0],
        horizon=horizon,
        num_cells=2,
        nu1=2.0,
        rho=0.5,
        cell_diameter=0.0,
        step_bucket=step_bucket,
    )
    settings.update(kwargs)
    return LCBT(**settings)


def update(lcbt, cell, node, reward, attacked):
    lcbt.update_episode(
        torch.tensor(cell),
        torch.tensor(node),
        torch.tensor(reward, dtype=torch.float64),
        torch.tensor(attacked),
    )


def play(lcbt, episodes, seed, batch=False):
    """Episodes chosen by ``lcbt``'s own walks (its trees expand), rewards from a seeded stream."""
    generator = torch.Generator().manual_seed(seed)
    for _ in range(episodes):
        length = int(torch.randint(1, lcbt.horizon + 1, (1,), generator=generator))
        cells = torch.randint(lcbt.num_cells, (length,), generator=generator)
        if batch:  # the batched path as well: every (step, cell) pair, more than 8 queries
            steps = torch.arange(lcbt.horizon).repeat_interleave(lcbt.num_cells)
            lcbt.select(steps, torch.arange(lcbt.num_cells).repeat(lcbt.horizon))
        node, _ = lcbt.select(torch.arange(length), cells)
        attacked = torch.rand(length, generator=generator) < 0.8
        reward = torch.randint(3, (length,), generator=generator).double() / 2
        lcbt.update_episode(cells, node, reward, attacked)


def same_state(first, second):
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


def test_lcbt_step_buckets_hand_computed_episodes_fill_the_block_trees():
    """Each step's own value goes into its block's tree; the width factor is the block's first
    step's (H - h + 1 at h = bB + 1); sum_h |T^h| counts the ceil(H / B) trees."""
    lcbt = build()  # H = 4, B = 2: steps 0, 1 in tree 0 (factor 4), steps 2, 3 in tree 1 (factor 2)
    assert (lcbt.num_trees, lcbt.num_nodes) == (2, 6)
    assert [lcbt.tree_of(t) for t in range(4)] == [0, 0, 1, 1]
    # Episode 1, backwards: step 3 unattacked (G = 0.125, rho_IS = 1); step 2: 1.0 + 0.125 = 1.125
    # into tree 1; steps 1 and 0 see a later attack (rho_IS = 0): their rewards alone, into tree 0.
    update(lcbt, [0, 1, 0, 0], [1, 2, 1, -1], [0.5, 0.25, 1.0, 0.125], [True, True, True, False])
    assert lcbt.statistics.cell_entries(0, 0) == {1: (1, 0.5)}
    assert lcbt.statistics.cell_entries(0, 1) == {2: (1, 0.25)}
    assert lcbt.statistics.cell_entries(1, 0) == {1: (1, 1.125)}
    # Episode 2: every step attacked in cell 0; two steps of one block update one node twice.
    update(lcbt, [0, 0, 0, 0], [1, 1, 2, 2], [0.5, 0.25, 1.0, 0.5], [True] * 4)
    assert lcbt.statistics.cell_entries(1, 0) == {1: (1, 1.125), 2: (2, 0.5 * 0.5 + 1.0 / 2)}
    mean = (1 - 1 / 3) * (0.5 * 0.5 + 0.25 / 2) + 0.5 / 3
    assert lcbt.statistics.cell_entries(0, 0)[1] == (3, pytest.approx(mean, abs=1e-15))
    assert (lcbt.episodes, lcbt.num_nodes) == (2, 6)  # no expansion (radii above the size term 1)
    root = u(2, 2, 6)
    size = 2.0 * 0.5
    for step in (2, 3):  # one tree, one factor: H - h + 1 = 2 at h = 3, for step 3 (h = 4) too
        lower, _ = lcbt.bounds(step, 0)
        assert lower.tolist() == [
            -INF,
            pytest.approx(1.125 - 2 * root / math.sqrt(2) - size, abs=1e-12),
            pytest.approx(0.75 - 2 * root / math.sqrt(4) - size, abs=1e-12),
        ]
        assert lcbt.confidence_scale(step) == 2 * root
    lower, _ = lcbt.bounds(1, 0)
    assert lower[1].item() == pytest.approx(mean - 4 * root / math.sqrt(6) - size, abs=1e-12)
    assert torch.equal(lcbt.bounds(0, 1)[0], lcbt.bounds(1, 1)[0])
    # The walk of a step reads its tree: in tree 1 (steps 2 and 3) B_1 < B_2, in tree 0 the
    # unvisited node 2 has B = -inf.
    node, action = lcbt.select(torch.tensor([2, 3, 0]), torch.tensor([0, 0, 0]))
    assert node.tolist() == [1, 1, 2] and action.tolist() == [[-0.5], [-0.5], [0.5]]


@pytest.mark.parametrize(("nu1", "nodes"), [(4.6, 3), (6.4, 5)])
def test_lcbt_step_buckets_expansion_rule_uses_the_block_factor(nu1, nodes):
    """With H = B = 2 the attacked step h = 2 expands with factor H - 1 + 1 = 2, not its own 1:
    nu1 rho = 2.3 lies between the two radii (1.55 and 3.09) and expands nothing; 3.2 does."""
    lcbt = build(horizon=2, step_bucket=2, num_cells=1, nu1=nu1)
    radius = u(1, 1, 3) / math.sqrt(2)
    assert radius < nu1 * 0.5 and (nu1 * 0.5 >= 2 * radius) == (nodes == 5)
    update(lcbt, [0, 0], [-1, 1], [0.5, 1.0], [False, True])
    assert lcbt.num_nodes == nodes
    per_step = build(horizon=2, step_bucket=1, num_cells=1, nu1=nu1)
    update(per_step, [0, 0], [-1, 1], [0.5, 1.0], [False, True])
    assert per_step.trees.size(1) == 5  # one tree per step: its own factor 1, always expanded


def test_lcbt_step_buckets_of_one_equal_the_default_on_a_random_stream():
    """step_bucket=1 is the default bit for bit: the same states and decisions, on both engines
    and both counts, along a stream of partial episodes with expansions and batched queries."""
    engines = [("python", "cell"), ("python", "node")]
    if numba_available():
        engines.append(("compiled", "cell"))
    for engine, counts in engines:
        options = dict(num_cells=2, cell_diameter=0.0, nu1=6.0, rho=0.6, counts=counts)
        default = LCBT([-1.0], [1.0], 5, **options, engine=engine)
        explicit = LCBT([-1.0], [1.0], 5, **options, step_bucket=1, engine=engine)
        assert type(explicit) is type(default) and explicit.num_trees == 5
        play(default, 80, seed=3, batch=True)
        play(explicit, 80, seed=3, batch=True)
        assert default.num_nodes > 20
        assert same_state(default.state_dict(), explicit.state_dict()), (engine, counts)
        assert int(default.state_dict()["step_bucket"]) == 1


def test_lcbt_step_buckets_paths_pick_the_same_nodes():
    """With B = 3 every WorTraverse path (one query, batched, dense) reads the step's tree."""
    lcbt = build(horizon=7, step_bucket=3, nu1=6.0, rho=0.6, num_cells=3)
    play(lcbt, 120, seed=5, batch=True)
    assert lcbt.num_trees == 3 and min(lcbt.trees.sizes) > 5
    steps = torch.arange(7).repeat_interleave(3).repeat(2)
    cells = torch.arange(3).repeat(7).repeat(2)
    batch, action = lcbt.select(steps, cells)
    for t, m, node, row in zip(steps.tolist(), cells.tolist(), batch.tolist(), action):
        tree = t // 3
        assert lcbt.select(torch.tensor([t]), torch.tensor([m]))[0].item() == node
        assert int(lcbt._select_dense(tree, torch.tensor([m]))[0]) == node
        assert torch.equal(row, lcbt.trees.center(tree, torch.tensor([node]))[0].float())


def test_lcbt_step_buckets_of_the_horizon_make_one_tree():
    """B = H: one tree for every step, every statistic in it, the factor H everywhere."""
    lcbt = build(horizon=4, step_bucket=4)
    assert (lcbt.num_trees, lcbt.num_nodes) == (1, 3)
    update(lcbt, [1, 1, 1, 1], [1, 2, 1, 2], [0.5, 0.25, 1.0, 0.0], [True, False, True, True])
    assert lcbt.statistics.cell_entries(0, 1) == {1: (2, 0.75), 2: (1, 0.0)}
    scales = {lcbt.confidence_scale(t) for t in range(4)}
    assert scales == {4 * u(2, 1, 3)}
    indices = [lcbt.node_index(t) for t in range(4)]
    assert all(torch.equal(index, indices[0]) for index in indices)
    nodes, _ = lcbt.select(torch.arange(4), torch.ones(4, dtype=torch.long))
    assert len(set(nodes.tolist())) == 1


def test_lcbt_step_buckets_with_a_horizon_not_divisible_by_the_bucket():
    """H = 5, B = 2: trees {0, 1}, {2, 3}, {4}; the last block's factor is H - 4 = 1."""
    lcbt = build(horizon=5, step_bucket=2)
    assert lcbt.num_trees == 3 and [lcbt.tree_of(t) for t in range(5)] == [0, 0, 1, 1, 2]
    update(lcbt, [0] * 5, [1, 1, 1, 1, 2], [0.0, 0.0, 0.5, 0.0, 0.25], [False] * 4 + [True])
    update(lcbt, [0] * 3, [1, 1, 2], [0.0, 0.0, 0.5], [False, False, True])
    root = u(2, 2, 9)
    assert lcbt.statistics.cell_entries(2, 0) == {2: (1, 0.25)}
    assert lcbt.statistics.cell_entries(1, 0) == {2: (1, 0.5)}
    assert lcbt.bounds(4, 0)[0][2].item() == pytest.approx(0.25 - 1 * root / math.sqrt(2) - 1.0)
    assert lcbt.bounds(2, 0)[0][2].item() == pytest.approx(0.5 - 3 * root / math.sqrt(2) - 1.0)
    assert lcbt.state_dict()["tree_sizes"].tolist() == [3, 3, 3]
    with pytest.raises(ValueError, match=r"node\[4\] = 3 is not a node of tree 2 \(it has 3"):
        update(lcbt, [0] * 5, [0, 0, 0, 0, 3], [0.0] * 5, [False] * 4 + [True])


@pytest.mark.parametrize("bucket", [0, -1, 5, 1.0, 2.5, "2", True, None])
def test_lcbt_step_buckets_rejects_bad_values(bucket):
    """step_bucket must be an int in [1, H]: other values raise a ValueError that names them."""
    with pytest.raises(ValueError, match=r"step_bucket must be an int in \[1, horizon=4\], got"):
        build(horizon=4, step_bucket=bucket, engine="python")


def test_lcbt_step_buckets_engine_choice():
    """ "auto" takes the Python engine for B != 1; "compiled" refuses B != 1 and names the fix."""
    assert build(step_bucket=2).engine == "python"
    if not numba_available():
        pytest.skip("the compiled engine needs numba")
    assert build(step_bucket=1).engine == "compiled"
    with pytest.raises(ValueError, match="implements step_bucket=1 only .*got 2 .*engine='python'"):
        build(step_bucket=2, engine="compiled")


def test_lcbt_step_buckets_state_round_trip_and_refusals(tmp_path):
    """A saved state (weights_only) resumes identically; one of another step_bucket, or with
    another number of trees, is refused naming the entry; a state without the entry is B = 1's."""
    lcbt = build(horizon=5, step_bucket=2, nu1=6.0, rho=0.6)
    play(lcbt, 60, seed=1)
    path = tmp_path / "lcbt.pt"
    torch.save(lcbt.state_dict(), path)
    state = torch.load(path, weights_only=True)
    assert int(state["step_bucket"]) == 2 and state["tree_sizes"].shape == (3,)
    # A node may be visited at each step of its block in one episode: T up to B k is valid.
    assert int(state["stats_count"].max()) > 1
    clone = build(horizon=5, step_bucket=2, nu1=6.0, rho=0.6)
    clone.load_state_dict(state)
    assert same_state(clone.state_dict(), lcbt.state_dict())
    play(lcbt, 10, seed=2, batch=True)
    play(clone, 10, seed=2, batch=True)
    assert same_state(clone.state_dict(), lcbt.state_dict())
    # A node visited at both steps of its block in one episode: T = 2 > k = 1 is valid there.
    twice = build(horizon=2, step_bucket=2)
    update(twice, [0, 0], [1, 1], [0.5, 0.5], [True, True])
    assert twice.state_dict()["stats_count"].tolist() == [2]
    build(horizon=2, step_bucket=2).load_state_dict(twice.state_dict())

    per_step = build(horizon=5, step_bucket=1, nu1=6.0, rho=0.6, engine="python")
    before = per_step.state_dict()
    with pytest.raises(
        ValueError,
        match="'step_bucket': the state is from an LCBT with step_bucket=2, this one has step_bucket=1",
    ):
        per_step.load_state_dict(state)
    with pytest.raises(
        ValueError,
        match="step_bucket=1 \\(it has no step_bucket entry\\), this one has step_bucket=2",
    ):
        clone.load_state_dict({k: v for k, v in before.items() if k != "step_bucket"})
    with pytest.raises(ValueError, match="'tree_sizes': the state has 5 trees, this LCBT has 3"):
        clone.load_state_dict(dict(before, step_bucket=torch.tensor(2)))
    with pytest.raises(ValueError, match="'step_bucket': expected shape"):
        clone.load_state_dict(dict(state, step_bucket=torch.tensor([2])))
    assert same_state(per_step.state_dict(), before)
    # A state saved before the option existed (no entry) loads as step_bucket=1.
    played = build(horizon=5, step_bucket=1, nu1=6.0, rho=0.6, engine="python")
    play(played, 30, seed=4)
    old = {k: v for k, v in played.state_dict().items() if k != "step_bucket"}
    per_step.load_state_dict(old)
    assert same_state(per_step.state_dict(), played.state_dict())


def _push_away(td):
    """An agent that always plays -1: outside the target set (target 0.5, radius 0.2)."""
    return td.set("action", torch.full(td.get("observation").shape, -1.0))


def _attack(step_bucket):
    env = DriftEnv([10, 7, 4])
    target = lambda obs: torch.full((*obs.shape[:-1], 1), 0.5)  # noqa: E731
    return LCBTAttack.from_env(
        env, target, 0.2, cells_per_dim=4, horizon=10, nu1=0.5, step_bucket=step_bucket
    )


def test_lcbt_step_buckets_attack_in_a_batched_torchrl_env():
    """LCBTAttack with step_bucket=5 in a batched TorchRL env: specs check, the record keeps the
    real step, and the trees are those of a replay of the recorded episodes through LCBT."""
    attack = _attack(5)
    assert (attack.lcbt.step_bucket, attack.lcbt.num_trees, attack.lcbt.engine) == (5, 2, "python")
    env = TransformedEnv(DriftEnv([10, 7, 4]), attack)
    check_env_specs(env)
    td = env.reset()
    records, rewards, dones = [], [], []
    for _ in range(38):  # ends with env 0 at step 8: its buffer holds steps of both trees
        data, td = env.step_and_maybe_reset(_push_away(td))
        records.append(data["next", "attack"].clone())
        rewards.append(data["next", "reward"][..., 0].clone())
        dones.append(data["next", "done"][..., 0].clone())
    steps = torch.stack([record["step"] for record in records])
    assert steps.max() == 9 and set(steps[:, 0].tolist()) == set(range(10))
    reference = _attack(5).lcbt
    episode = {i: [] for i in range(3)}
    for record, reward, done in zip(records, rewards, dones):
        for i in range(3):
            step, cell = int(record["step"][i]), int(record["cell"][i])
            chosen, action = reference.select(torch.tensor([step]), torch.tensor([cell]))
            assert int(record["node"][i]) == int(chosen)
            assert torch.equal(record["action"][i], action[0])
            episode[i].append((cell, int(chosen), float(reward[i]), True))
        for i in range(3):
            if done[i]:
                cell, node, reward_, hit = (torch.tensor(c) for c in zip(*episode[i]))
                reference.update_episode(cell, node, reward_.double(), hit)
                episode[i] = []
    assert attack.lcbt.episodes == reference.episodes > 5
    assert same_state(attack.lcbt.state_dict(), reference.state_dict())
    # Mid-episode state round trip: the buffers' nodes are checked against each step's tree.
    state = env.transform.state_dict()
    other = TransformedEnv(DriftEnv([10, 7, 4]), _attack(5))
    other.reset()
    other.transform.load_state_dict(state)
    assert same_state(other.transform.lcbt.state_dict(), attack.lcbt.state_dict())
    with pytest.raises(ValueError, match="step_bucket"):
        TransformedEnv(DriftEnv([10, 7, 4]), _attack(2)).transform.load_state_dict(state)


def test_lcbt_step_buckets_from_lcbt_train_to_the_attack(tmp_path):
    """--step-bucket reaches make_attack's LCBT and config.json's resolved attack settings."""
    from torchrl_lcbt.envs import make_attack
    from torchrl_lcbt.trainers.builders import make_attack as build_attack
    from torchrl_lcbt.trainers.cli import parse
    from torchrl_lcbt.trainers.config import (
        ConfigError,
        attack_overrides,
        load_config,
        resolve,
        save_config,
    )

    assert make_attack("slider", "lcbt", step_bucket=5).lcbt.num_trees == 2
    config = parse(["--env", "slider", "--attack", "lcbt", "--step-bucket", "5"])
    assert attack_overrides(config)["step_bucket"] == 5 and resolve(config).step_bucket == 5
    assert build_attack(resolve(config), None).lcbt.step_bucket == 5
    save_config(resolve(config), tmp_path / "config.json")
    assert json.loads((tmp_path / "config.json").read_text())["step_bucket"] == 5
    assert load_config(tmp_path / "config.json").step_bucket == 5
    assert resolve(parse(["--env", "slider", "--attack", "lcbt"])).step_bucket == 1
    assert resolve(parse(["--env", "slider", "--attack", "none"])).step_bucket is None
    for bad in ("0", "11"):
        with pytest.raises(ConfigError, match=rf"--step-bucket must be in \[1, 10\] .*got {bad}"):
            resolve(parse(["--env", "slider", "--attack", "lcbt", "--step-bucket", bad]))
