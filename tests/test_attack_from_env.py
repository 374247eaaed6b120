"""``LCBTAttack.from_env`` and ``OracleAttack.from_env``: the attack read from the env's specs."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Unbounded
from torchrl.envs import Compose, GymEnv, StepCounter, TransformedEnv
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
from torchrl_lcbt.envs import (
    ENV_NAMES,
    get_settings,
    make_attack,
    make_env,
    make_target_policy,
    make_worst_action,
)

from torchrl_lcbt import LCBT, GridPartition, LCBTAttack, OracleAttack, TargetActionSet


def _damping(obs):
    return (-0.5 * obs[..., 2:3]).clamp(-2.0, 2.0)


def _attack(env):
    transform = env.transform
    return transform[-1] if isinstance(transform, Compose) else transform


def _decisions(env, episodes, seed):
    """Executed actions and records of ``episodes`` episodes of random agent actions (seeded)."""
    generator = torch.Generator().manual_seed(seed)
    spec = env.action_spec
    low, high = spec.space.low, spec.space.high

    def agent(td):
        noise = torch.rand(td.batch_size + spec.shape[len(td.batch_size) :], generator=generator)
        return td.set("action", low + (high - low) * noise)

    env.set_seed(seed)
    attack = _attack(env)
    horizon = attack.lcbt.horizon if hasattr(attack, "lcbt") else 10
    data = env.rollout(episodes * horizon, agent, break_when_any_done=False)
    return data["next", "attack"]


def _assert_same(first: TransformedEnv, second: TransformedEnv, episodes: int = 6) -> None:
    one = _decisions(first, episodes, seed=3)
    two = _decisions(second, episodes, seed=3)
    assert one["attacked"].any()
    for field in ("action", "attacked", "node", "cell", "step"):
        assert torch.equal(one[field], two[field]), field
    attacks = _attack(first), _attack(second)
    assert attacks[0].stats()["attack_cost"] == attacks[1].stats()["attack_cost"]
    if hasattr(attacks[0], "lcbt"):
        states = attacks[0].lcbt.state_dict(), attacks[1].lcbt.state_dict()
        assert states[0].keys() == states[1].keys()
        for key in states[0]:
            assert torch.equal(states[0][key], states[1][key]), key


def _pendulum():
    return TransformedEnv(GymEnv("Pendulum-v1"), StepCounter(max_steps=20))


def test_attack_from_env_pendulum_matches_the_hand_wired_attack():
    """On Pendulum, from_env takes the hand-wired attack's decisions and ends with its trees."""
    env = _pendulum()
    env.append_transform(
        LCBTAttack.from_env(env, _damping, radius=0.4, cells_per_dim=[4, 4, 8], engine="python")
    )
    partition = GridPartition(low=[-1.0, -1.0, -8.0], high=[1.0, 1.0, 8.0], cells_per_dim=[4, 4, 8])
    lcbt = LCBT(
        low=[-2.0],
        high=[2.0],
        horizon=20,
        num_cells=partition.num_cells,
        cell_diameter=partition.diameter,
        engine="python",
    )
    hand = _pendulum()
    hand.append_transform(LCBTAttack(lcbt, partition, TargetActionSet(_damping, radius=0.4)))
    attack = _attack(env)
    assert attack.lcbt.cell_diameter == partition.diameter > 0
    assert (attack.lcbt.horizon, attack.partition.num_cells) == (20, 128)
    _assert_same(env, hand)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_attack_from_env_paper_env_matches_make_attack(name):
    """On each paper env, from_env with the paper's values decides as make_attack's attack."""
    settings = get_settings(name)
    env = make_env(name, batch_size=(3,), seed=0)
    attack = LCBTAttack.from_env(
        env,
        make_target_policy(name),
        settings.radius,
        cells_per_dim=settings.cells_per_dim,
        nu1=settings.nu1,
        rho=settings.rho,
        warmup_episodes=settings.warmup["ppo"],
    )
    hand = make_attack(name, "lcbt", algo="ppo")  # PPO: no warm-up in any env, so attacks happen
    assert attack.lcbt.cell_diameter == hand.lcbt.cell_diameter == hand.partition.diameter
    assert attack.lcbt.horizon == settings.horizon
    _assert_same(
        TransformedEnv(env, attack), TransformedEnv(make_env(name, batch_size=(3,), seed=0), hand)
    )


def test_attack_from_env_oracle_matches_make_attack():
    """OracleAttack.from_env on the Slider replaces actions exactly as make_attack's oracle."""
    env = make_env("slider", batch_size=(3,), seed=0)
    attack = OracleAttack.from_env(
        env, make_target_policy("slider"), 0.0625, worst_action=make_worst_action("slider")
    )
    hand = make_attack("slider", "oracle")
    _assert_same(
        TransformedEnv(env, attack),
        TransformedEnv(make_env("slider", batch_size=(3,), seed=0), hand),
    )


def test_attack_from_env_takes_a_target_set():
    """A TargetActionSet is used as given; giving a radius as well is refused."""
    env = _pendulum()
    target = TargetActionSet(_damping, radius=0.3, norm="inf")
    attack = LCBTAttack.from_env(env, target, cells_per_dim=2)
    assert attack.target is target
    with pytest.raises(ValueError, match="radius must be None"):
        LCBTAttack.from_env(env, target, 0.3, cells_per_dim=2)
    with pytest.raises(ValueError, match="radius .* is required"):
        LCBTAttack.from_env(env, _damping, cells_per_dim=2)


def test_attack_from_env_refuses_an_unbounded_observation_spec_and_says_what_to_pass():
    """An unbounded observation spec is refused, naming observation_low/high; with them it builds."""
    env = TransformedEnv(ContinuousActionVecMockEnv(), StepCounter(max_steps=5))
    with pytest.raises(ValueError, match="Unbounded.*pass observation_low= and observation_high="):
        LCBTAttack.from_env(env, lambda obs: obs, radius=0.1, cells_per_dim=2)
    attack = LCBTAttack.from_env(
        env,
        lambda obs: obs,
        radius=0.1,
        cells_per_dim=[2, 1, 1, 1, 1, 1, 3],
        observation_low=[-1.0] * 7,
        observation_high=[1.0] * 7,
    )
    assert attack.partition.num_cells == 6
    assert attack.lcbt.cell_diameter == attack.partition.diameter
    with pytest.raises(ValueError, match="pass both observation_low and observation_high"):
        LCBTAttack.from_env(
            env, lambda obs: obs, radius=0.1, cells_per_dim=2, observation_low=[-1.0] * 7
        )
    with pytest.raises(ValueError, match="have 2 entries, the observation .* has 7"):
        LCBTAttack.from_env(
            env,
            lambda obs: obs,
            radius=0.1,
            cells_per_dim=2,
            observation_low=[-1.0, -1.0],
            observation_high=[1.0, 1.0],
        )


def test_attack_from_env_refuses_an_unbounded_action_spec():
    """An unbounded action spec is refused by every attack, saying how to bound it."""
    env = ContinuousActionVecMockEnv(action_spec=Unbounded(shape=(7,)))
    for build in (
        lambda: LCBTAttack.from_env(
            env,
            lambda obs: obs,
            radius=0.1,
            cells_per_dim=2,
            horizon=5,
            observation_low=[-1.0] * 7,
            observation_high=[1.0] * 7,
        ),
        lambda: OracleAttack.from_env(env, lambda obs: obs, 0.1, worst_action=lambda o, s: o),
    ):
        with pytest.raises(TypeError, match="bounded continuous action spec.*ClipTransform"):
            build()


def test_attack_from_env_needs_a_horizon_and_names_the_ways_to_give_one():
    """Without a StepCounter limit, an env horizon or horizon=, the error says what to pass."""
    env = GymEnv("Pendulum-v1")
    with pytest.raises(
        ValueError, match=r"pass horizon=H, or truncate .*StepCounter\(max_steps=H\)"
    ):
        LCBTAttack.from_env(env, _damping, radius=0.4, cells_per_dim=2)
    assert LCBTAttack.from_env(env, _damping, 0.4, cells_per_dim=2, horizon=7).lcbt.horizon == 7


def test_attack_from_env_names_a_missing_key():
    """A key the env does not have is refused, listing the keys it has."""
    env = _pendulum()
    with pytest.raises(KeyError, match="no observation entry 'state'.*'observation'"):
        LCBTAttack.from_env(env, _damping, 0.4, cells_per_dim=2, observation_key="state")
    with pytest.raises(KeyError, match="no action entry 'torque'"):
        OracleAttack.from_env(
            env, _damping, 0.4, worst_action=lambda o, s: o[:, :1], action_key="torque"
        )


def test_lcbt_cell_diameter_is_required():
    """LCBT has no default for d_s: leaving it out raises instead of dropping the state term."""
    with pytest.raises(TypeError, match="cell_diameter"):
        LCBT([-1.0], [1.0], horizon=2, num_cells=3)


def test_attack_from_env_passes_the_confidence_width_to_its_trees():
    """confidence_width reaches the LCBT (Python engine, as LCBT itself picks) and changes its
    bounds after an episode; a bad value is refused as LCBT refuses it."""
    attacks = [
        LCBTAttack.from_env(_pendulum(), _damping, 0.3, cells_per_dim=2, confidence_width=width)
        for width in (1.0, 0.1)
    ]
    assert attacks[1].lcbt.confidence_width == 0.1 and attacks[1].lcbt.engine == "python"
    for attack in attacks:
        attack.lcbt.update_episode(
            cell=torch.tensor([0, 1]),
            node=torch.tensor([1, 1]),
            reward=torch.tensor([0.5, 1.0]),
            attacked=torch.tensor([True, True]),
        )
    wide, narrow = (attack.lcbt.bounds(0, 0)[0][1].item() for attack in attacks)
    assert narrow > wide  # a narrower width: a larger lower bound
    with pytest.raises(ValueError, match="confidence_width"):
        LCBTAttack.from_env(_pendulum(), _damping, 0.3, cells_per_dim=2, confidence_width=0.0)
