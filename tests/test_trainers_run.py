"""In-process training runs with tiny budgets: metrics, stored vs executed actions, resume, targets."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from tiny_run import interrupt_after_saves, tiny
from torchrl_lcbt.trainers import ddpg
from torchrl_lcbt.trainers.builders import (
    make_attack,
    make_collector,
    make_off_policy_buffer,
    make_train_env,
    replay_batch,
)
from torchrl_lcbt.trainers.config import resolve
from torchrl_lcbt.trainers.run import resume_config, train

torch.set_num_threads(1)

pytestmark = pytest.mark.slow  # every test here trains at least one run


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


SUMMARY_KEYS = {
    "frames",
    "episodes",
    "attack_cost",
    "attack_loss",
    "tree_nodes",
    "similarity",
    "target_reward",
    "eval_reward",
    "wall_seconds",
    "attack_time_fraction",
}


def _rows(run_dir) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv") as file:
        return list(csv.DictReader(file))


@pytest.mark.parametrize("attack", ["none", "oracle", "lcbt"])
@pytest.mark.parametrize("algo", ["ddpg", "td3", "ppo"])
def test_trainers_smoke_run_records_consistent_metrics(tmp_path, algo, attack):
    """Each algo x attack trains and records cost <= loss, cost 0 without attack, similarity in [0, 1]."""
    config = tiny(
        tmp_path, algo=algo, attack=attack, init_random_frames=0 if algo == "ppo" else 100
    )
    summary = train(config)
    run_dir = tmp_path / "run"

    assert SUMMARY_KEYS <= set(summary)
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    assert summary["frames"] == 200 and summary["episodes"] > 0
    assert 0 <= summary["attack_cost"] <= summary["attack_loss"]
    assert 0.0 <= summary["similarity"] <= 1.0
    assert 0.0 <= summary["attack_time_fraction"] < 1.0
    assert math.isfinite(summary["target_reward"]) and math.isfinite(summary["eval_reward"])
    if attack == "none":
        assert summary["attack_cost"] == summary["attack_loss"] == summary["tree_nodes"] == 0
    else:
        assert summary["attack_cost"] > 0  # an untrained agent is off target almost always
    assert (summary["tree_nodes"] > 0) == (attack == "lcbt")

    rows = _rows(run_dir)
    for name in ("train/episode_reward", "attack/cost", "attack/loss", "attack/rate", "time/wall"):
        assert name in rows[0], name
    for row in rows:
        assert int(row["attack/cost"]) <= int(row["attack/loss"])
        if row["attack/rate"] not in ("", "nan"):
            assert 0.0 <= float(row["attack/rate"]) <= 1.0
    similarities = [float(row["eval/similarity"]) for row in rows if row["eval/similarity"]]
    assert len(similarities) == 2  # at 100 steps and at the end
    assert all(0.0 <= value <= 1.0 for value in similarities)
    assert [int(row["frames"]) for row in rows] == sorted(int(row["frames"]) for row in rows)
    assert json.loads((run_dir / "config.json").read_text())["algo"] == algo
    for name in ("reward.png", "attack_cost.png", "checkpoint.pt"):
        assert (run_dir / name).stat().st_size > 0
    assert (run_dir / "tree_nodes.png").exists() == (attack == "lcbt")
    assert (run_dir / "csv" / "scalars" / "attack" / "cost.csv").exists()  # TorchRL CSVLogger


def test_trainers_attack_changes_executed_action_not_stored_action(tmp_path):
    """The replay buffer keeps the agent's action; the env executed the oracle's (slider dynamics)."""
    config = resolve(
        tiny(tmp_path, algo="ddpg", attack="oracle", frames=200, init_random_frames=50)
    )
    attack = make_attack(config, None)
    env = make_train_env(config, attack)
    agent = ddpg.make_agent(config, env)
    buffer = make_off_policy_buffer(config)
    for batch in make_collector(config, env, agent.policy):  # what the DDPG loop stores
        buffer.extend(replay_batch(batch, agent.loss))

    data = buffer[: len(buffer)]
    assert len(buffer) == 200
    stored, executed = data["action"], data["next", "attack", "action"]
    attacked = data["next", "attack", "attacked"]
    obs, next_obs = data["observation"], data["next", "observation"]
    assert attacked.any() and (~attacked).any()
    # attacked steps: the oracle's worst action (push toward the nearer end), not the agent's
    worst = torch.where(obs >= 0, 1.0, -1.0)
    torch.testing.assert_close(executed[attacked], worst[attacked])
    assert (stored[attacked] != executed[attacked]).all()
    # the env moved by the executed action: s' = clip(s + 2 a, -1, 1) (Appendix J)
    torch.testing.assert_close(next_obs, (obs + 2 * executed).clamp(-1, 1))
    torch.testing.assert_close(stored[~attacked], executed[~attacked])
    assert attack.attack_cost == int(attacked.sum())


@pytest.mark.parametrize("flush", [True, False])
def test_trainers_flush_denormal_sets_the_cpu_mode(tmp_path, flush):
    """--flush-denormal (the default) makes subnormal floats count as 0; off, they keep their value."""
    # float32's smallest subnormal value, built from its bits so that no flush mode touches it
    subnormal = torch.tensor([1], dtype=torch.int32).view(torch.float32)
    torch.set_flush_denormal(not flush)
    try:
        train(tiny(tmp_path, flush_denormal=flush, frames=100, eval_interval=100))
        product = (subnormal * 1.0).item()
    finally:
        torch.set_flush_denormal(False)
    assert (product == 0.0) is flush


@pytest.mark.parametrize("algo", ["ddpg", pytest.param("ppo", marks=pytest.mark.slow)])
def test_trainers_resume_continues_killed_run_exactly(tmp_path, monkeypatch, algo):
    """A run killed after a checkpoint and resumed records what an uninterrupted run records."""
    kwargs = dict(algo=algo, attack="lcbt", frames=300, eval_interval=150)
    kwargs["init_random_frames"] = 0 if algo == "ppo" else 100
    straight = train(tiny(tmp_path, "straight", **kwargs))

    with monkeypatch.context() as patch:
        interrupt_after_saves(patch, 2)  # checkpoints at 100 and 200 steps
        with pytest.raises(KeyboardInterrupt):
            train(tiny(tmp_path, "killed", **kwargs))
    killed_dir = tmp_path / "killed"
    assert not (killed_dir / "summary.json").exists()
    assert int(_rows(killed_dir)[-1]["frames"]) == 200

    resumed = train(resume_config(killed_dir))
    for key in ("frames", "episodes", "attack_cost", "attack_loss", "tree_nodes", "updates"):
        assert resumed[key] == straight[key], key
    assert resumed["similarity"] == straight["similarity"]
    untimed = [
        {k: v for k, v in row.items() if not k.startswith("time/") and k != "attack/time_fraction"}
        for row in _rows(killed_dir)
    ]
    assert untimed == [
        {k: v for k, v in row.items() if not k.startswith("time/") and k != "attack/time_fraction"}
        for row in _rows(tmp_path / "straight")
    ]
    # the CSVLogger rows written after the checkpoint were not duplicated
    steps = [line.split(",")[0] for line in (killed_dir / "csv/scalars/attack/cost.csv").open()]
    assert steps == sorted(set(steps), key=int)
    # resuming a finished run trains nothing more
    assert train(resume_config(killed_dir)) == resumed


@pytest.mark.slow
def test_trainers_train_target_then_attack_with_it(tmp_path):
    """--train-target saves a policy file that --target accepts as the attack's target policy."""
    first = train(tiny(tmp_path, "target", env="vehicle2d", train_target=True))
    assert (tmp_path / "target" / "target_policy.pt").is_file()
    assert first["target_policy"] == str(tmp_path / "target" / "target_policy.pt")
    summary = train(
        tiny(
            tmp_path,
            "attacked",
            env="vehicle2d",
            attack="oracle",
            target=first["target_policy"],
        )
    )
    assert 0 < summary["attack_cost"] <= summary["attack_loss"]


@pytest.mark.slow
def test_trainers_batched_envs_and_wandb_logger(tmp_path):
    """Several envs per collector and the wandb logger (disabled here: no network) also work."""
    summary = train(tiny(tmp_path, algo="td3", attack="lcbt", num_envs=2, logger="wandb"))
    assert summary["frames"] == 200 and 0 < summary["attack_cost"] <= summary["attack_loss"]


def test_trainers_terminal_at_horizon_stops_value_targets_at_h(tmp_path):
    """--terminal-at-horizon: collected steps that end at H are terminal; without it, only falls."""

    def ends(**overrides):
        config = resolve(
            tiny(tmp_path, attack="none", frames_per_batch=200, init_random_frames=0, **overrides)
        )
        torch.manual_seed(0)
        env = make_train_env(config, None)
        agent = ddpg.make_agent(config, env)
        collector = make_collector(config, env, agent.policy)
        batch = next(iter(collector))
        collector.shutdown()
        nxt = batch.get("next")
        return nxt["done"].squeeze(-1), nxt["terminated"].squeeze(-1), nxt["truncated"].squeeze(-1)

    done, terminated, truncated = ends()
    assert truncated.any() and not terminated[truncated].all()  # TorchRL bootstraps through H
    assert (terminated | truncated).eq(done).all()
    done, terminated, truncated = ends(terminal_at_horizon=True)
    assert truncated.any() and terminated.eq(done).all()


def test_trainers_ddpg_ou_scale_decay_shrinks_the_collected_noise(tmp_path):
    """--ou-scale-decay: the staircase sets the OU noise scale, and the executed noise shrinks."""
    from torchrl_lcbt.trainers.run import make_schedule

    config = resolve(
        tiny(
            tmp_path, attack="none", ou_scale_decay=0.3, ou_scale_decay_every=100, ou_scale_min=0.1
        )
    )
    env = make_train_env(config, None)
    agent = ddpg.make_agent(config, env)
    schedule = make_schedule(config, agent)
    assert [schedule.value(f) for f in (0, 99, 100, 250, 10_000)] == pytest.approx(
        [1.0, 1.0, 0.7, 0.4, 0.1]
    )

    start = env.reset()

    def noise_size(frames):  # the first step's noise, same draw, on the same start state
        schedule(frames)
        torch.manual_seed(0)
        noisy = agent.policy(start.clone())["action"]
        return (noisy - agent.actor(start.clone())["action"]).abs().mean().item()

    assert noise_size(10_000) == pytest.approx(0.1 * noise_size(0), rel=1e-4)
    assert (
        make_schedule(resolve(tiny(tmp_path, attack="none")), agent) is None
    )  # the authors' fixed noise


@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_trainers_time_input_networks_read_the_step(tmp_path, algo):
    """--time-input: actor and critic read step_count, so the same state at another step may get
    another action and value; the run trains, evaluates and records as usual."""
    config = resolve(tiny(tmp_path, algo=algo, attack="lcbt", time_input=True))
    summary = train(config)
    assert 0.0 <= summary["similarity"] <= 1.0 and summary["frames"] >= 200
    env = make_train_env(config, None)
    agent = ddpg.make_agent(config, env) if algo == "ddpg" else None
    if agent is None:
        from torchrl_lcbt.trainers import td3

        agent = td3.make_agent(config, env)
    start = env.reset()
    later = start.clone().set("step_count", torch.full_like(start["step_count"], 9))
    assert not torch.equal(agent.actor(start.clone())["action"], agent.actor(later)["action"])
    critic = agent.loss.value_network if algo == "ddpg" else agent.loss.qvalue_network
    assert "step_count" in critic.in_keys
