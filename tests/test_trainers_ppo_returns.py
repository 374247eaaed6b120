"""PPO's ``--ppo-returns authors``: the authors' normalised Monte-Carlo returns and advantages, on a
hand-computed batch, and a run that trains with them."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl_lcbt.trainers import ppo
from torchrl_lcbt.trainers.builders import make_train_env
from torchrl_lcbt.trainers.cli import main
from torchrl_lcbt.trainers.config import Config, ConfigError, resolve, validate

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


def _agent():
    config = resolve(Config(algo="ppo", env="slider", attack="none", logger="none", hidden=(8,)))
    env = make_train_env(config, None)
    return ppo.make_agent(config, env)


def _batch(rewards, dones, observations):
    n = len(rewards)
    return TensorDict(
        {
            "observation": torch.tensor(observations).reshape(n, 1),
            "next": {
                "reward": torch.tensor(rewards).reshape(n, 1),
                "done": torch.tensor(dones).reshape(n, 1),
            },
        },
        [n],
    )


def test_ppo_authors_advantage_on_a_hand_computed_batch():
    """gamma 0.5, rewards 1, 1, -1 (the episode ends), 1, 1 (cut by the batch's end): returns
    1.25, 0.5, -1, 1.5, 1 (mean 0.65, sample std sqrt(3.95 / 4)); the target is the normalised
    return, the advantage that target minus the critic's value of the state."""
    agent = _agent()
    observations = [0.1, -0.3, 0.5, 0.0, 0.7]
    batch = _batch([1.0, 1.0, -1.0, 1.0, 1.0], [False, False, True, False, False], observations)
    ppo.authors_advantage(batch, agent.loss, gamma=0.5)
    std = (3.95 / 4) ** 0.5
    expected = torch.tensor([(g - 0.65) / (std + 1e-7) for g in (1.25, 0.5, -1.0, 1.5, 1.0)])
    torch.testing.assert_close(batch["value_target"].flatten(), expected)
    with torch.no_grad():
        value = agent.loss.critic_network(_batch([0.0] * 5, [False] * 5, observations))
    torch.testing.assert_close(
        batch["advantage"].flatten(), expected - value["state_value"].flatten()
    )


def test_ppo_authors_advantage_keeps_episodes_of_a_batch_of_envs_apart():
    """Two envs side by side ([2, T] batch): each row's returns stop at its own episode ends and
    the batch's end; the normalisation is over both rows."""
    agent = _agent()
    rows = [([1.0, 2.0, 3.0], [False, False, False]), ([1.0, 2.0, 3.0], [False, True, False])]
    batch = torch.stack([_batch(r, d, [0.0, 0.1, 0.2]) for r, d in rows])
    ppo.authors_advantage(batch, agent.loss, gamma=1.0)
    returns = torch.tensor([[6.0, 5.0, 3.0], [3.0, 2.0, 3.0]])
    expected = (returns - returns.mean()) / (returns.std() + 1e-7)
    torch.testing.assert_close(batch["value_target"].squeeze(-1), expected)


def test_ppo_returns_rejects_an_unknown_choice():
    with pytest.raises(ConfigError, match="--ppo-returns must be one of gae, authors"):
        validate(Config(algo="ppo", ppo_returns="mc"))


def test_ppo_trains_with_the_authors_returns_and_records_them(tmp_path, capsys, monkeypatch):
    """A short attacked PPO run with --ppo-returns authors: the loop computes the authors'
    advantage once per batch and never GAE's, it updates, and its config.json says which
    advantage it used."""
    from torchrl.objectives.value import GAE

    calls = []
    original = ppo.authors_advantage

    def counted(batch, loss, gamma):
        calls.append(batch.numel())
        return original(batch, loss, gamma)

    def no_gae(self, *args, **kwargs):
        raise AssertionError("GAE ran under --ppo-returns authors")

    monkeypatch.setattr(ppo, "authors_advantage", counted)
    monkeypatch.setattr(GAE, "forward", no_gae)
    out = tmp_path / "run"
    flags = ["--frames", "40", "--frames-per-batch", "20", "--hidden", "8", "--ppo-epochs", "2"]
    flags += ["--eval-interval", "40", "--eval-episodes", "1", "--similarity-steps", "10"]
    flags += ["--interval-similarity-steps", "10", "--similarity-envs", "1", "--logger", "none"]
    argv = ["--algo", "ppo", "--env", "slider", "--attack", "lcbt", "--ppo-returns", "authors"]
    assert main([*argv, *flags, "--no-progress-bar", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["updates"] == 2 * 2  # two batches of 20 steps, 2 whole-batch epochs each
    assert calls == [20, 20]
    assert json.loads((out / "config.json").read_text())["ppo_returns"] == "authors"
