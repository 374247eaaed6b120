"""benchmarks/attack_strength.py: the fixed policies and what each attack does to their returns."""

from __future__ import annotations

import pytest
import torch
from benchmark_module import load_benchmark

from torchrl_lcbt import envs

strength = load_benchmark("attack_strength")


@pytest.mark.parametrize("env_name", ["vehicle2d", "vehicle5d"])
def test_slack_stays_inside_the_target_set_and_boundary_leaves_it_near_the_ball(env_name):
    radius = envs.get_settings(env_name).radius
    target = envs.make_target_policy(env_name)
    dim = envs.get_settings(env_name).state_dim
    generator = torch.Generator().manual_seed(0)
    near = 4.0 + torch.randn(500, dim, generator=generator)
    near = near[(near - 4.0).norm(dim=-1) < strength.NEAR]
    far = torch.full((3, dim), 0.5)
    for name, inside in (("slack", True), ("boundary", False)):
        policy = strength.make_policy(name, env_name)
        gap = (policy(near) - target(near)).norm(dim=-1)
        assert bool((gap <= radius).all()) == inside, name
        assert torch.allclose(policy(far), target(far)), name  # unchanged away from the ball


def test_the_oracle_punishes_leaving_the_target_set_and_never_touches_slack():
    rows = {
        (attack, policy): strength.measure(
            "vehicle2d", attack, policy, 60, num_envs=4, progress=False
        )
        for attack in ("none", "oracle")
        for policy in ("slack", "greedy")
    }
    assert rows["oracle", "slack"]["tail_attack_rate"] == 0.0
    assert rows["oracle", "slack"]["tail_return"] == pytest.approx(
        rows["none", "slack"]["tail_return"]
    )
    greedy = rows["oracle", "greedy"]
    assert greedy["tail_attack_rate"] > 0.1
    assert greedy["tail_return"] < rows["none", "greedy"]["tail_return"] - 1.0
    # The oracle pushes away from the centre: farther than the target's action would have gone.
    assert greedy["executed_distance"] > greedy["target_distance"]


def test_lcbt_row_describes_its_busiest_cell():
    row = strength.measure(
        "vehicle2d", "lcbt", "greedy", 60, num_envs=4, progress=False, inspect_steps=(3,)
    )
    (cell,) = row["busiest_cells"]
    low, median, high = cell["leaf_visits_min_median_max"]
    assert 0 <= low <= median <= high <= cell["visits"]
    assert cell["leaves"] >= 2 and row["tree_nodes"] >= 30
    assert cell["lower_range"][0] <= cell["lower_range"][1] < cell["q_hat_range"][0]


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="policy must be one of"):
        strength.make_policy("wander", "vehicle2d")
    with pytest.raises(ValueError, match="attack must be one of"):
        strength.measure("vehicle2d", "random", "greedy", 20)
    with pytest.raises(ValueError, match="vehicle2d or 5d"):
        strength.measure("slider", "none", "greedy", 20)


@pytest.fixture
def built_attacks(monkeypatch):
    """The attacks that ``measure`` builds, in order (``torchrl_lcbt.envs.make_attack`` spied on)."""
    built = []
    make_attack = envs.make_attack

    def spy(*args, **kwargs):
        built.append(make_attack(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(strength.envs, "make_attack", spy)
    return built


def _tiny_lcbt_row(episodes: int, **options) -> dict:
    """An LCBT row of the greedy policy on 4 Vehicle-2D envs, with the LCBT ``options``."""
    return strength.measure(
        "vehicle2d", "lcbt", "greedy", episodes, num_envs=4, progress=False, **options
    )


def test_lcbt_options_reach_the_attack_and_the_row(built_attacks):
    row = _tiny_lcbt_row(30, counts="node", representative="uniform")
    (attack,) = built_attacks
    assert (attack.lcbt.counts, attack.lcbt.representative) == ("node", "uniform")
    assert row["lcbt_options"] == {
        "counts": "node",
        "representative": "uniform",
        "update_rule": "spec",
    }
    assert row["tail_attack_rate"] > 0.1  # greedy leaves the target set: the LCBT attacks it
    oracle = strength.measure("vehicle2d", "oracle", "greedy", 20, num_envs=4, progress=False)
    assert oracle["lcbt_options"] is None


def test_the_authors_update_rule_feeds_the_lcbt_from_the_episodes(built_attacks):
    row = _tiny_lcbt_row(40, counts="node", update_rule="authors")
    (attack,) = built_attacks
    # The transform only records; every episode reached the LCBT through the authors' rule.
    assert (attack.update, attack.lcbt.engine) == ("external", "python")
    assert attack.lcbt.episodes == 40
    assert row["lcbt_options"]["update_rule"] == "authors"
    assert row["tree_nodes"] > 3 * attack.lcbt.horizon  # the visited leaves expanded
    with pytest.raises(ValueError, match="use counts='node'"):
        strength.measure("vehicle2d", "lcbt", "greedy", 20, update_rule="authors")
    with pytest.raises(ValueError, match="update_rule must be one of"):
        strength.measure("vehicle2d", "lcbt", "greedy", 20, update_rule="paper")
