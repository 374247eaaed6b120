"""OracleAttack replaces out-of-target actions by the supplied worst action."""

import pytest
import torch
from drift_env import DriftEnv
from test_lcbt_attack import push_away, target_policy
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_lcbt import OracleAttack, TargetActionSet


def worst(obs, step):
    """The DriftEnv's worst action: -1 (farthest from 0.5)... made step-dependent to check `step`."""
    return torch.where(step.unsqueeze(-1) % 2 == 0, -torch.ones_like(obs), torch.ones_like(obs))


def make_env(lengths=(10,), warmup_episodes=0):
    attack = OracleAttack(
        worst, TargetActionSet(target_policy, 0.2), warmup_episodes=warmup_episodes
    )
    return TransformedEnv(DriftEnv(list(lengths)), attack)


def test_oracle_attack_single_trans_env_check():
    """check_env_specs passes with the oracle's attack record."""
    check_env_specs(make_env())


def test_oracle_attack_executes_the_worst_action_and_keeps_the_agents():
    """The base env executes worst_action(obs, step); the data keeps the agent's action."""
    env = make_env(lengths=(3, 4))
    collector = Collector(
        env, lambda td: td.set("action", torch.zeros(2, 1)), frames_per_batch=16, total_frames=16
    )
    data = next(iter(collector))
    collector.shutdown()
    step = data["next", "attack", "step"]
    assert (data["action"] == 0).all()
    assert torch.equal(data["next", "executed"][..., 0], torch.where(step % 2 == 0, -1.0, 1.0))
    assert (data["next", "attack", "node"] == -1).all() and (
        data["next", "attack", "cell"] == -1
    ).all()
    assert env.transform.attack_cost == env.transform.attack_loss == 16


def test_oracle_attack_warmup_and_target_actions_pass_through():
    """Warm-up episodes and actions inside the target set are executed unchanged."""
    env = make_env(lengths=(2,), warmup_episodes=1)
    data = env.rollout(4, push_away, break_when_any_done=False)
    assert data["next", "attack", "attacked"].tolist() == [False, False, True, True]
    inside = env.rollout(2, lambda td: td.set("action", torch.tensor([0.55])))
    assert torch.equal(inside["next", "executed"], inside["action"])


def test_oracle_attack_rejects_a_misshapen_worst_action():
    """A worst_action of the wrong shape raises naming the expected shape."""
    attack = OracleAttack(lambda obs, step: torch.zeros(3), TargetActionSet(target_policy, 0.2))
    env = TransformedEnv(DriftEnv([5]), attack)
    with pytest.raises(
        ValueError, match="worst_action must return actions of shape \\(1, 1\\), got \\(3,\\)"
    ):
        env.rollout(2, push_away)
    with pytest.raises(TypeError, match="worst_action must be callable"):
        OracleAttack(3, TargetActionSet(target_policy, 0.2))
