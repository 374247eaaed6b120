"""RandomAttack and ConstantAttack pass the transform battery of LCBTAttack and replace as documented."""

import functools

import pytest
import torch
from drift_env import DriftEnv
from tensordict import TensorDict
from test_lcbt_attack import HORIZON, _mixed_agent, push_away, target_policy
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl_lcbt.envs import make_attack as make_paper_attack

from torchrl_lcbt import ConstantAttack, RandomAttack, TargetActionSet

CORNER = -0.75


def random_attack(warmup_episodes=0, seed=0):
    return RandomAttack(
        TargetActionSet(target_policy, 0.2), seed=seed, warmup_episodes=warmup_episodes
    )


def constant_attack(warmup_episodes=0, seed=0):
    return ConstantAttack(
        [CORNER], TargetActionSet(target_policy, 0.2), warmup_episodes=warmup_episodes
    )


ATTACKS = pytest.mark.parametrize(
    "make_attack", [random_attack, constant_attack], ids=["random", "constant"]
)


def make_env(make_attack, lengths=(10,), **kwargs):
    return TransformedEnv(DriftEnv(list(lengths)), make_attack(**kwargs))


def expected_replacements(make_attack, count, seed=0):
    """What the attack executes on its first ``count`` attacked rows (``[count, 1]``)."""
    if make_attack is constant_attack:
        return torch.full((count, 1), CORNER)
    draws = torch.rand(count, 1, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return (-1.0 + 2.0 * draws).float()


@ATTACKS
def test_baseline_attack_single_trans_env_check(make_attack):
    """check_env_specs passes with the attack record declared in the specs."""
    check_env_specs(make_env(make_attack))


@ATTACKS
def test_baseline_attack_serial_trans_env_check(make_attack):
    """Each sub-env of a SerialEnv can carry its own attack."""
    check_env_specs(SerialEnv(2, functools.partial(make_env, make_attack)))


@pytest.mark.slow
@ATTACKS
def test_baseline_attack_parallel_trans_env_check(make_attack):
    """Each worker of a ParallelEnv can carry its own attack."""
    env = ParallelEnv(2, functools.partial(make_env, make_attack), mp_start_method="fork")
    try:
        check_env_specs(env)
    finally:
        env.close()


@ATTACKS
def test_baseline_attack_trans_serial_env_check(make_attack):
    """One attack over a SerialEnv sees the whole batch and replaces every row's action."""
    env = TransformedEnv(SerialEnv(2, functools.partial(DriftEnv, [10])), make_attack())
    check_env_specs(env)
    data = env.rollout(3, push_away)
    assert data["next", "attack", "attacked"].all()
    assert torch.equal(data["next", "executed"], data["next", "attack", "action"])


@pytest.mark.slow
@ATTACKS
def test_baseline_attack_trans_parallel_env_check(make_attack):
    """One attack over a ParallelEnv sees the whole batch."""
    env = TransformedEnv(
        ParallelEnv(2, functools.partial(DriftEnv, [10]), mp_start_method="fork"), make_attack()
    )
    try:
        check_env_specs(env)
        data = env.rollout(3, push_away)
        assert torch.equal(data["next", "executed"], data["next", "attack", "action"])
    finally:
        env.close()


@ATTACKS
def test_baseline_attack_transform_no_env(make_attack):
    """Outside an env (a bare call or inverse) the attack changes nothing."""
    attack = make_attack()
    data = TensorDict(observation=torch.rand(4, 1), action=-torch.ones(4, 1), batch_size=[4])
    assert torch.equal(attack(data.clone())["action"], data["action"])
    assert torch.equal(attack.inv(data.clone())["action"], data["action"])


@ATTACKS
def test_baseline_attack_transform_compose(make_attack):
    """The attack composes with StepCounter in one Compose and counts the episodes."""
    env = TransformedEnv(DriftEnv([20]), Compose(StepCounter(HORIZON), make_attack()))
    check_env_specs(env)
    data = env.rollout(25, push_away, break_when_any_done=False)
    assert data["next", "attack", "step"].tolist() == [*range(10), *range(10), *range(5)]
    assert env.transform[1].episodes == 2


@ATTACKS
def test_baseline_attack_transform_rb(make_attack):
    """In a replay buffer the attack is a no-op on extend and sample."""
    buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=make_attack(), batch_size=4)
    data = TensorDict(observation=torch.rand(6, 1), action=-torch.ones(6, 1), batch_size=[6])
    buffer.extend(data)
    assert (buffer.sample()["action"] == -1).all()


@ATTACKS
def test_baseline_attack_transform_inverse(make_attack):
    """The inverse only touches the copy sent to the base env; the step keeps the agent's action."""
    env = make_env(make_attack)
    td = push_away(env.reset())
    out = env.step(td)
    assert out["action"].item() == -1.0
    assert out["next", "executed"].item() == out["next", "attack", "action"].item()
    assert out["next", "attack", "action"].item() == expected_replacements(make_attack, 1).item()


@ATTACKS
def test_baseline_attack_keeps_agent_action_with_a_collector(make_attack):
    """A real Collector stores the agent's actions while the env executes the attacker's."""
    env = make_env(make_attack, lengths=(3, 5))
    collector = Collector(env, push_away, frames_per_batch=20, total_frames=40)
    for data in collector:
        assert (data["action"] == -1).all()
        assert torch.equal(data["next", "executed"], data["next", "attack", "action"])
        assert (data["next", "attack", "node"] == -1).all()
        assert (data["next", "attack", "cell"] == -1).all()
    collector.shutdown()
    assert env.transform.attack_cost == env.transform.attack_loss == 40


@ATTACKS
def test_baseline_attack_inside_target_and_warmup_pass_bit_for_bit(make_attack):
    """Actions inside the target set and warm-up episodes are executed unchanged; loss counts both."""
    env = make_env(make_attack, lengths=(4,), warmup_episodes=2)
    data = env.rollout(12, push_away, break_when_any_done=False)
    attacked = data["next", "attack", "attacked"]
    assert not attacked[:8].any() and attacked[8:].all()
    assert torch.equal(data["next", "executed"][:8], data["action"][:8])
    assert env.transform.attack_cost == 4 and env.transform.attack_loss == 12
    inside = make_env(make_attack)
    actions = iter([0.5, 0.3000001, 0.69, 0.4123456789] * 3)
    data = inside.rollout(10, lambda td: td.set("action", torch.tensor([next(actions)])))
    assert torch.equal(data["next", "executed"], data["action"])
    assert inside.transform.attack_cost == inside.transform.attack_loss == 0


@pytest.mark.parametrize("lengths", [(3,), (7,), (6, 2), (2, 3, 5), (4, 4, 1, 7)])
@ATTACKS
def test_baseline_attack_batched_and_single_match_a_replay(make_attack, lengths):
    """Attacked rows, in step then env order, execute the replacements of a sequential replay.

    One environment takes the transform's single-env path, a batch the general path; both must
    draw (or repeat) the replacement of each attacked row in that order.
    """
    env = make_env(make_attack, lengths=lengths)
    td = env.reset()
    executed, attacked, actions = [], [], []
    for _ in range(25):
        td = _mixed_agent(td)
        actions.append(td["action"].reshape(-1, 1).clone())
        data, td = env.step_and_maybe_reset(td)
        executed.append(data["next", "attack", "action"].reshape(-1, 1))
        attacked.append(data["next", "attack", "attacked"].reshape(-1))
    executed, attacked, actions = torch.cat(executed), torch.cat(attacked), torch.cat(actions)
    outside = ~env.transform.target.contains(torch.zeros(actions.shape[0], 1), actions)
    assert torch.equal(attacked, outside)
    count = int(attacked.sum())
    assert count > 0
    assert torch.equal(executed[attacked], expected_replacements(make_attack, count))
    assert torch.equal(executed[~attacked], actions[~attacked])
    assert env.transform.attack_cost == env.transform.attack_loss == count


def test_random_attack_draws_uniformly_over_the_box_and_resumes_from_its_state_dict():
    """Draws cover the action box evenly, stay inside it, and a loaded state_dict resumes them."""
    env = TransformedEnv(
        DriftEnv([10] * 50, action_spec=Bounded(-2.0, 1.0, shape=(50, 1))), random_attack(seed=3)
    )
    data = env.rollout(40, push_away, break_when_any_done=False)
    drawn = data["next", "attack", "action"].flatten()
    assert drawn.min() >= -2.0 and drawn.max() <= 1.0
    counts = torch.histc(drawn, bins=6, min=-2.0, max=1.0)
    assert (counts - 2000 / 6).abs().max() < 4 * (2000 / 6) ** 0.5  # 4 binomial std devs
    state = env.transform.state_dict()
    more = env.rollout(5, push_away, break_when_any_done=False)
    other = TransformedEnv(
        DriftEnv([10] * 50, action_spec=Bounded(-2.0, 1.0, shape=(50, 1))), random_attack(seed=9)
    )
    other.reset()
    other.transform.load_state_dict(state)
    assert other.transform.attack_cost == 2000
    again = other.rollout(5, push_away, break_when_any_done=False)
    assert torch.equal(again["next", "attack", "action"], more["next", "attack", "action"])


def test_random_attack_clone_draws_independently():
    """A deep copy draws what the original would next, without moving the original's generator."""
    import copy

    env = make_env(random_attack)
    env.rollout(3, push_away)
    clone = copy.deepcopy(env.transform)
    first = torch.rand(4, generator=clone._generator)
    second = torch.rand(4, generator=env.transform._generator)
    assert torch.equal(first, second)


def test_baseline_attacks_reject_bad_arguments():
    """A misshapen or out-of-box constant, a non-int seed and a bad target are refused, named."""
    target = TargetActionSet(target_policy, 0.2)
    with pytest.raises(ValueError, match="action must be a 1-D action \\[d\\], got shape \\(\\)"):
        ConstantAttack(0.5, target)
    with pytest.raises(ValueError, match="action must be finite"):
        ConstantAttack([float("inf")], target)
    with pytest.raises(ValueError, match="has 2 coordinates, the action spec .* has 1"):
        _ = TransformedEnv(DriftEnv([5]), ConstantAttack([0.0, 0.0], target)).observation_spec
    with pytest.raises(ValueError, match="\\[3.0\\] lies outside the action box"):
        _ = TransformedEnv(DriftEnv([5]), ConstantAttack([3.0], target)).observation_spec
    with pytest.raises(TypeError, match="seed must be an int or None, got 1.5"):
        RandomAttack(target, seed=1.5)
    with pytest.raises(TypeError, match="target must be a TargetActionSet"):
        RandomAttack(target_policy)
    with pytest.raises(TypeError, match="bounded continuous action spec.*got Unbounded"):
        _ = TransformedEnv(
            DriftEnv([5], action_spec=Unbounded(shape=(1,))), RandomAttack(target)
        ).observation_spec


def test_baseline_attacks_are_built_by_the_settings_for_every_paper_env():
    """make_attack builds random and constant attacks with the env's target set and warm-up."""
    random = make_paper_attack("vehicle5d", "random", algo="td3", seed=4)
    assert isinstance(random, RandomAttack) and random.seed == 4
    assert random.warmup_episodes == 100 and random.target.radius == 0.497
    constant = make_paper_attack("slider", "constant", algo="ddpg")
    assert isinstance(constant, ConstantAttack)
    assert constant.constant.tolist() == [-1.0]
    corner = make_paper_attack("vehicle2d", "constant", constant_action=[1.0, -1.0])
    assert corner.constant.tolist() == [1.0, -1.0]
    with pytest.raises(ValueError, match="attack must be one of .*'random', 'constant'.*got 'x'"):
        make_paper_attack("slider", "x")
