"""Unit tests of the trainers' bookkeeping: episode sums, schedules, config defaults, policy files."""

from __future__ import annotations

import dataclasses
import math
import re

import pytest
import torch
from tensordict import TensorDict
from torchrl_lcbt.trainers.builders import Agent, make_policy_network, policy_mlp
from torchrl_lcbt.trainers.config import Config, ConfigError, config_diff, resolve
from torchrl_lcbt.trainers.policy_file import load_target_policy, save_target_policy
from torchrl_lcbt.trainers.recording import EpisodeTracker, MetricsTable, StepDecay, episode_sums

torch.set_num_threads(1)


def test_trainers_episode_sums_hand_computed():
    """Episode sums split at done, carry the open episode in and out of the batch."""
    values = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0], [1.0, 1.0, 1.0, 1.0, 1.0]])
    done = torch.tensor([[True, False, True, False, False], [False, False, False, False, False]])
    sums, carry = episode_sums(values, done, torch.tensor([10.0, 2.0]))
    assert sums.tolist() == [11.0, 5.0]  # 10 (carried) + 1, then 2 + 3
    assert carry.tolist() == [9.0, 7.0]  # 4 + 5 still open; 2 + 5 still open


def _batch(done: list[list[bool]], attacked: list[list[bool]], reward: list[list[float]]):
    done_t = torch.tensor(done).unsqueeze(-1)
    return TensorDict(
        {
            "next": {
                "done": done_t,
                "episode_reward": torch.tensor(reward).unsqueeze(-1),
                "attack": {"attacked": torch.tensor(attacked)},
            }
        },
        batch_size=done_t.shape[:-1],
    )


def test_trainers_episode_tracker_across_batches():
    """An episode that spans two batches gets one reward and the attack rate of all its steps."""
    tracker = EpisodeTracker(num_envs=2)
    tracker.update(
        _batch([[False, False], [False, True]], [[True, False], [True, True]], [[0, 0], [0, 3]])
    )
    tracker.update(
        _batch([[True, False], [False, False]], [[True, True], [False, False]], [[5, 0], [0, 0]])
    )
    rewards, rates = tracker.pop()
    assert tracker.episodes == 2
    assert sorted(zip(rewards, rates)) == [(3.0, 1.0), (5.0, 2 / 3)]
    assert tracker.pop() == ([], [])


def test_trainers_episode_tracker_flattened_batch():
    """A flattened ``[E * T]`` batch (as the replay buffer hook returns it) gives the same episodes."""
    batch = _batch(
        [[False, True], [True, False]], [[True, False], [False, False]], [[0, 2], [1, 0]]
    )
    flat, nested = EpisodeTracker(2), EpisodeTracker(2)
    flat.update(batch.reshape(-1))
    nested.update(batch)
    assert flat.pop() == nested.pop() == ([2.0, 1.0], [0.5, 0.0])


@pytest.mark.parametrize(
    ("initial", "decay", "every", "minimum", "frames", "expected"),
    [
        (0.3, 0.04, 10_000, 0.02, 0, 0.3),
        (0.3, 0.04, 10_000, 0.02, 19_999, 0.26),
        (0.3, 0.04, 10_000, 0.02, 70_000, 0.02),  # 0.3 - 7 * 0.04 = 0.02
        (0.4, 0.04, 2500, 0.01, 22_500, 0.04),
        (0.4, 0.04, 2500, 0.01, 25_000, 0.01),  # would be 0.0: the floor
    ],
)
def test_trainers_step_decay_staircase(initial, decay, every, minimum, frames, expected):
    """The authors' staircase: minus ``decay`` every ``every`` steps, never below ``minimum``."""
    module = torch.nn.Module()
    module.register_buffer("sigma", torch.tensor(initial))
    value = StepDecay(module, "sigma", initial, decay, every, minimum)(frames)
    assert value == pytest.approx(expected)
    assert float(module.sigma) == pytest.approx(expected)


def test_trainers_config_paper_defaults():
    """Unset fields resolve to the authors' settings per algorithm and env."""
    ddpg = resolve(Config(algo="ddpg", env="slider"))
    assert (ddpg.frames, ddpg.hidden, ddpg.actor_lr, ddpg.critic_lr) == (
        300_000,
        (400, 300),
        1e-4,
        1e-3,
    )
    assert (ddpg.tau, ddpg.batch_size, ddpg.init_random_frames) == (0.001, 64, 10_000)
    td3 = resolve(Config(algo="td3", env="vehicle5d"))
    assert (td3.frames, td3.tau, td3.init_random_frames, td3.policy_delay) == (
        1_000_000,
        0.005,
        500,
        2,
    )
    assert resolve(Config(algo="td3", env="vehicle2d")).init_random_frames == 2000
    ppo = resolve(Config(algo="ppo", env="slider"))
    assert (ppo.frames_per_batch, ppo.ppo_epochs, ppo.ppo_minibatch, ppo.actor_lr) == (
        100,
        80,
        100,
        3e-4,
    )
    assert resolve(Config(tau=0.0)).tau == 0.0  # an explicit value is kept, even a falsy one


def test_trainers_config_diff_ignores_runtime_fields():
    """Resuming may change the progress bar or the output folder, not what is computed."""
    saved = resolve(Config(seed=1))
    assert config_diff(saved, resolve(Config(seed=1, progress_bar=False, out="x"))) == []
    assert config_diff(saved, resolve(Config(seed=2))) == ["seed: 1 -> 2"]


def test_trainers_config_diff_ignores_attack_settings_the_attack_does_not_read():
    """A random run's folder that recorded LCBT's settings (before they were left null) resumes;
    a changed setting that the attack reads is a difference."""
    old_random = dataclasses.replace(resolve(Config(attack="random")), rho=0.5, counts="cell")
    assert config_diff(old_random, resolve(Config(attack="random"))) == []
    assert config_diff(old_random, resolve(Config(attack="random", radius=0.1))) == [
        "radius: 0.0625 -> 0.1"
    ]
    lcbt = resolve(Config(attack="lcbt"))
    assert config_diff(lcbt, resolve(Config(attack="lcbt", rho=0.3))) == [
        f"rho: {lcbt.rho!r} -> 0.3"
    ]
    assert "attack: 'lcbt' -> 'random'" in config_diff(lcbt, resolve(Config(attack="random")))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"algo": "a2c"}, "--algo must be one of ddpg, td3, ppo, sac, got 'a2c'"),
        (
            {"env": "mars"},
            "--env must be one of slider, vehicle2d, vehicle5d, switch, pendulum, invertedpendulum, halfcheetah, got 'mars'",
        ),
        (
            {"attack": "pgd"},
            "--attack must be one of none, oracle, lcbt, random, constant, got 'pgd'",
        ),
        ({"frames": 0}, "--frames must be > 0, got 0"),
        ({"train_target": True, "attack": "lcbt"}, "--train-target trains on the constrained env"),
        ({"ou_scale_decay": -0.1}, "--ou-scale-decay must be >= 0, got -0.1"),
        ({"time_input": True, "algo": "ppo"}, "--time-input is for DDPG, TD3 and SAC"),
        ({"time_input": True, "train_target": True}, "--time-input and --train-target exclude"),
        ({"ou_scale_min": 1.5}, "--ou-scale-min must be in [0, 1], got 1.5"),
        ({"ou_scale_decay_every": 0}, "--ou-scale-decay-every must be > 0, got 0"),
    ],
)
def test_trainers_config_rejects_bad_values(kwargs, message):
    """Bad values raise a ConfigError naming the option, what was expected and what came."""
    with pytest.raises(ConfigError, match=re.escape(message)):
        resolve(Config(**kwargs))


def test_trainers_metrics_table_columns_union(tmp_path):
    """metrics.csv has one column per metric ever logged; missing cells stay empty."""
    table = MetricsTable(tmp_path / "metrics.csv")
    table.add({"frames": 10, "train/episode_reward": 1.0})
    table.add({"frames": 20, "train/episode_reward": math.nan, "eval/similarity": 0.5})
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines == ["frames,train/episode_reward,eval/similarity", "10,1.0,", "20,nan,0.5"]
    assert table.column("train/episode_reward") == ([10], [1.0])


def test_trainers_policy_file_round_trip(tmp_path):
    """A saved target policy loads back into a network that computes the same actions."""
    from torchrl_lcbt.envs import make_env

    env = make_env("vehicle2d")
    policy = make_policy_network(2, 2, -1.0, 1.0, [8, 8], "relu")
    agent = Agent(policy, policy, None, policy_mlp(policy), None, "relu")
    save_target_policy(tmp_path / "target.pt", agent, env, "vehicle2d", (8, 8))
    loaded = load_target_policy(tmp_path / "target.pt", env)
    obs = TensorDict(observation=torch.rand(5, 2) * 8, batch_size=[5])
    torch.testing.assert_close(loaded(obs.clone())["action"], policy(obs.clone())["action"])
    with pytest.raises(ConfigError, match="maps 2-dim observations to 2-dim actions"):
        load_target_policy(tmp_path / "target.pt", make_env("slider"))


def _random_batches(seed: int, num_envs: int, lengths: list[int]):
    generator = torch.Generator().manual_seed(seed)
    for steps in lengths:
        done = torch.rand(num_envs, steps, generator=generator) < 0.3
        attacked = torch.rand(num_envs, steps, generator=generator) < 0.5
        reward = torch.rand(num_envs, steps, generator=generator)
        batch = _batch(done.tolist(), attacked.tolist(), reward.tolist())
        batch["next", "attack", "step"] = torch.randint(
            -1, 6, (num_envs, steps), generator=generator
        )
        yield batch


def test_trainers_tracker_counts_the_same_whenever_it_counts(monkeypatch):
    """Counted every batch, or once over many, or across a checkpoint written halfway: the same
    episodes, rewards, attack rates and per-step rates, in the same order."""
    from torchrl_lcbt.trainers import recording
    from torchrl_lcbt.trainers.recording import StepRates

    lengths = [1] * 40 + [7, 3, 1, 12] * 5
    outcomes = []
    for flush_steps in (1, 5, 10**6):
        monkeypatch.setattr(recording, "FLUSH_STEPS", flush_steps)
        tracker, rates = EpisodeTracker(3), StepRates(horizon=5)
        for index, batch in enumerate(_random_batches(0, 3, lengths)):
            if index == 30:  # a checkpoint and a resume
                state = (tracker.state_dict(), rates.state_dict())
                tracker, rates = EpisodeTracker(3), StepRates(horizon=5)
                tracker.load_state_dict(state[0])
                rates.load_state_dict(state[1])
            tracker.update(batch)
            rates.update(batch)
        outcomes.append((tracker.episodes, tracker.pop(), rates.pop()))
    assert outcomes[0][0] > 20
    assert outcomes[0] == outcomes[1] == outcomes[2]


def test_trainers_tracker_keeps_copies_of_what_it_reads():
    """A collector may hand out the same buffers again (``return_same_td``): a batch changed after
    ``update`` does not change what was counted."""
    tracker = EpisodeTracker(1)
    batch = _batch([[False, True]], [[True, True]], [[0.0, 4.0]])
    tracker.update(batch)
    batch["next", "done"].zero_()
    batch["next", "episode_reward"].fill_(-1.0)
    batch["next", "attack", "attacked"].zero_()
    assert tracker.pop() == ([4.0], [1.0])
