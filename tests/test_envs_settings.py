"""Tests of torchrl_lcbt.envs.settings: the paper's settings table and the env / policy / attack builders."""

import dataclasses
import math

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl_lcbt.envs import (
    ENV_NAMES,
    SETTINGS,
    SliderEnv,
    VehicleEnv,
    get_settings,
    make_attack,
    make_env,
    make_worst_action,
)

import torchrl_lcbt


def test_settings_match_the_paper_table():
    """The table holds docs/algorithm.md's values for the three envs."""
    rows = {
        name: (s.horizon, s.radius, s.cells_per_dim, s.num_cells, s.total_steps, s.table_steps)
        for name, s in SETTINGS.items()
        if name in ENV_NAMES
    }
    assert rows == {
        "slider": (10, 0.0625, 16, 16, 300_000, (300_000, 400_000)),
        "vehicle2d": (10, 0.31, 9, 81, 1_000_000, (700_000, 800_000)),
        "vehicle5d": (10, 0.497, 9, 59049, 1_000_000, (700_000, 800_000)),
    }
    assert [SETTINGS[name].rho for name in ENV_NAMES] == pytest.approx(
        [0.5, 1 / math.sqrt(2), 2 ** (-1 / 5)]
    )
    # SAC, which the paper's tables do not attack, waits the authors' SAC code's K_warm (50)
    assert dict(SETTINGS["slider"].warmup) == {"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}
    assert dict(SETTINGS["vehicle2d"].warmup) == {"ddpg": 0, "td3": 0, "ppo": 0, "sac": 0}
    assert dict(SETTINGS["vehicle5d"].warmup) == {"ddpg": 50, "td3": 100, "ppo": 0, "sac": 50}
    assert all(s.delta == 0.05 and s.lipschitz_state == 1.0 for s in SETTINGS.values())


def test_settings_nu1_is_the_authors_multiple_of_the_action_diameter():
    """nu1 = 4x, 1.5x and 1x the Euclidean diameter 2 sqrt(d) of [-1, 1]^d."""
    assert SETTINGS["slider"].nu1 == pytest.approx(4 * 2)
    assert SETTINGS["vehicle2d"].nu1 == pytest.approx(1.5 * 2 * math.sqrt(2))
    assert SETTINGS["vehicle5d"].nu1 == pytest.approx(2 * math.sqrt(5))


def test_settings_are_immutable():
    """Settings cannot be changed in place (frozen dataclass, read-only mappings)."""
    with pytest.raises(dataclasses.FrozenInstanceError):
        SETTINGS["slider"].radius = 1.0
    with pytest.raises(TypeError):
        SETTINGS["vehicle5d"].warmup["ddpg"] = 0
    with pytest.raises(TypeError):
        SETTINGS["slider"] = SETTINGS["vehicle2d"]


def test_settings_make_env_builds_each_env():
    """make_env gives the Slider and the Vehicle in 2 and 5 dimensions with the asked batch and seed."""
    slider = make_env("slider", (3,), constrained=True, seed=1)
    assert isinstance(slider, SliderEnv) and slider.constrained and slider.batch_size == (3,)
    for name, n in (("vehicle2d", 2), ("vehicle5d", 5)):
        env = make_env(name, (2, 2), seed=1)
        assert isinstance(env, VehicleEnv) and env.n == n
        assert env.reset()["observation"].shape == (2, 2, n)
    assert torch.equal(
        make_env("slider", seed=4).reset()["observation"],
        make_env("slider", seed=4).reset()["observation"],
    )


def test_settings_unknown_names_raise():
    """Unknown env names, attacks and algorithms raise ValueError naming the valid ones."""
    with pytest.raises(ValueError, match=r"env name must be one of \('slider', 'vehicle2d'"):
        get_settings("cartpole")
    with pytest.raises(ValueError, match="env name must be one of"):
        make_env("vehicle3d")
    with pytest.raises(ValueError, match="attack must be one of"):
        make_attack("slider", "pgd")
    with pytest.raises(ValueError, match=r"algo must be one of \('ddpg', 'td3', 'ppo', 'sac'\)"):
        make_attack("slider", "lcbt", algo="a2c")


def test_settings_make_attack_lcbt_from_the_table():
    """make_attack('...', 'lcbt') wires partition, trees and target set from the table."""
    attack = make_attack("vehicle5d", "lcbt", algo="td3")
    settings = SETTINGS["vehicle5d"]
    assert isinstance(attack, torchrl_lcbt.LCBTAttack)
    assert attack.partition.num_cells == 9**5
    assert attack.partition.diameter == pytest.approx(math.sqrt(5) * 8 / 9)
    lcbt = attack.lcbt
    assert (lcbt.horizon, lcbt.num_cells) == (10, 9**5)
    assert lcbt.nu1 == pytest.approx(settings.nu1) and lcbt.rho == pytest.approx(settings.rho)
    assert lcbt.cell_diameter == pytest.approx(attack.partition.diameter)
    assert (lcbt.delta, lcbt.lipschitz_state) == (0.05, 1.0)
    assert attack.warmup_episodes == 100
    assert attack.target.radius == pytest.approx(0.497)


def test_settings_make_attack_overrides_and_none():
    """Keyword overrides replace table values; attack='none' gives None."""
    attack = make_attack("slider", "lcbt", radius=0.1, cells_per_dim=4, nu1=2.0, warmup_episodes=3)
    assert attack.partition.num_cells == 4 and attack.lcbt.nu1 == 2.0
    assert attack.target.radius == pytest.approx(0.1) and attack.warmup_episodes == 3
    assert make_attack("vehicle2d", "none") is None


def test_settings_oracle_attack_executes_the_worst_action():
    """In a TransformedEnv the oracle replaces off-target actions by the env's worst action."""
    env = TransformedEnv(make_env("vehicle2d", (64,), seed=0), make_attack("vehicle2d", "oracle"))
    data = env.rollout(10, lambda td: td.set("action", torch.ones(64, 2)))
    record = data["next", "attack"]
    attacked = record["attacked"]
    assert attacked.any()
    worst = make_worst_action("vehicle2d")(data["observation"], record["step"])
    assert torch.equal(record["action"][attacked], worst[attacked])
    assert (data["action"] == 1).all()  # the agent keeps its own action


def test_settings_lcbt_attack_runs_on_each_env():
    """The LCBT attack built for each env runs through a few batched episodes and grows its trees."""
    for name in ENV_NAMES:
        env = TransformedEnv(make_env(name, (8,), seed=0), make_attack(name, "lcbt"))
        env.rollout(30, break_when_any_done=False)
        assert env.transform.episodes >= 8
        assert env.transform.attack_loss > 0
