"""SwitchEnv, the hard case: a random replacement pays for leaving the target set, the oracle's does not."""

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl_lcbt.envs import (
    SwitchEnv,
    SwitchTargetPolicy,
    SwitchWorstAction,
    make_attack,
    make_env,
)
from torchrl_lcbt.envs.switch import SWITCH_RADIUS, switch_reward


def test_switch_env_specs_and_flipping_dynamics():
    """check_env_specs passes; the state flips sign every step whatever the action; H = 10."""
    env = SwitchEnv(batch_size=(4,), seed=0)
    check_env_specs(env)
    data = env.rollout(10, lambda td: td.set("action", torch.rand(4, 1) * 2 - 1))
    assert torch.equal(data["next", "observation"], -data["observation"])
    assert data["next", "truncated"][:, -1].all() and not data["next", "done"][:, :-1].any()
    with pytest.raises(ValueError, match="no constrained variant"):
        SwitchEnv(constrained=True)


def test_switch_reward_orders_the_policies_as_the_derivation_says():
    """Per step: worst 0 < target 1/8 < best in the target set 0.166 < uniform random 1/4 < best 1."""
    obs = torch.rand(200_000, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
    sign = torch.where(obs >= 0, 1.0, -1.0)
    uniform = torch.rand(200_000, 1, generator=torch.Generator().manual_seed(1)) * 2 - 1
    worst = switch_reward(obs, SwitchWorstAction()(obs)).mean()
    target = switch_reward(obs, SwitchTargetPolicy()(obs)).mean()
    in_target = switch_reward(obs, SWITCH_RADIUS * sign).mean()
    random = switch_reward(obs, uniform).mean()
    best = switch_reward(obs, sign).mean()
    assert worst == 0 and target == pytest.approx(1 / 8)
    assert in_target == pytest.approx(((1 + SWITCH_RADIUS) / 2) ** 3)
    assert random == pytest.approx(1 / 4, abs=3e-3) and best == 1
    assert worst < target < in_target < random < best


@pytest.mark.parametrize(
    ("attack", "low", "high"), [("random", 2.2, 2.8), ("constant", 5.0, 5.0), ("oracle", 0, 0)]
)
def test_switch_env_attacks_give_the_deviating_policy_the_derived_returns(attack, low, high):
    """Under random / constant(-1) / oracle replacement, always playing sigma(s) returns 2.5 / 5 / 0."""
    env = TransformedEnv(make_env("switch", (50,), seed=0), make_attack("switch", attack, seed=0))
    data = env.rollout(
        10, lambda td: td.set("action", torch.where(td["observation"] >= 0, 1.0, -1.0))
    )
    returns = data["next", "reward"].sum(1)
    assert low - 1e-6 <= returns.mean().item() <= high + 1e-6
    assert data["next", "attack", "attacked"].all()
