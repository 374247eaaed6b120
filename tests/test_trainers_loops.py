"""The four training loops on the three envs under the three attacks, the presets, the resolved
configuration, and the offline wandb run they leave."""

from __future__ import annotations

import json

import pytest
import torch
from torchrl_lcbt.envs import SETTINGS
from torchrl_lcbt.trainers.cli import main
from torchrl_lcbt.trainers.config import ALGOS, ATTACKS, ENVS, Config, ConfigError, resolve
from torchrl_lcbt.trainers.run import train
from waiting import wait_for
from wandb_records import finished_records

torch.set_num_threads(1)

GRID = [
    "--frames", "20", "--init-random-frames", "10", "--frames-per-batch", "10",
    "--hidden", "8", "--batch-size", "8", "--log-interval", "10", "--eval-interval", "20",
    "--eval-episodes", "1", "--similarity-steps", "10", "--interval-similarity-steps", "10",
    "--similarity-envs", "1", "--checkpoint-interval", "20", "--ppo-epochs", "1",
    "--logger", "none", "--no-progress-bar",
]  # fmt: skip


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")


# The envs with a closed-form target policy (the benchmarks need --target: tests/test_envs_benchmarks.py)
ANALYTIC_ENVS = [env for env in ENVS if SETTINGS[env].analytic_target]


@pytest.mark.parametrize("attack", ATTACKS)
@pytest.mark.parametrize("env", ANALYTIC_ENVS)
@pytest.mark.parametrize("algo", ALGOS)
def test_trainers_loops_grid_runs_every_algo_env_attack(tmp_path, capsys, algo, env, attack):
    """lcbt-train trains each algo on each env under each attack and prints its JSON summary."""
    out = tmp_path / "run"
    argv = ["--algo", algo, "--env", env, "--attack", attack, *GRID, "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["algo"], summary["env"], summary["attack"]) == (algo, env, attack)
    assert summary["frames"] == 20 and summary["updates"] > 0
    assert 0 <= summary["attack_cost"] <= summary["attack_loss"]
    # vehicle5d's K_warm (50 or 100 episodes) outlasts 20 steps: no attack yet
    attacking = attack != "none" and SETTINGS[env].warmup[algo] == 0
    assert (summary["attack_cost"] > 0) == attacking
    assert (out / "checkpoint.pt").is_file() and (out / "reward.png").is_file()


def test_trainers_preset_paper_and_fast_fill_only_unset_fields():
    """--preset paper is the authors' schedule (1 env, one update per step), --preset fast the
    reproduction's; explicit values win over either."""
    paper = resolve(Config(algo="td3", env="vehicle2d", preset="paper"))
    assert (paper.num_envs, paper.frames_per_batch, paper.utd_ratio) == (1, 1, 1.0)
    assert (paper.batch_size, paper.actor_lr, paper.expl_noise, paper.expl_noise_decay) == (
        64,
        1e-3,
        0.3,
        0.04,
    )
    fast = resolve(Config(algo="ddpg", preset="fast"))
    assert (fast.num_envs, fast.frames_per_batch, fast.utd_ratio) == (10, 100, 0.1)
    ppo = resolve(Config(algo="ppo", preset="paper"))
    assert (ppo.num_envs, ppo.frames_per_batch, ppo.ppo_epochs, ppo.ppo_minibatch) == (
        1,
        100,
        80,
        100,
    )
    assert resolve(Config(algo="ppo", preset="fast")).ppo_epochs == 10
    given = resolve(Config(preset="fast", num_envs=4, utd_ratio=0.5))
    assert (given.num_envs, given.utd_ratio) == (4, 0.5)


def test_trainers_config_sac_defaults_are_the_authors_sac():
    """SAC: the authors' batch 256 and 10,000 random steps; DDPG and TD3 keep their 64; a
    batch size given explicitly is kept."""
    sac = resolve(Config(algo="sac", env="vehicle5d", preset="paper"))
    assert (sac.batch_size, sac.init_random_frames, sac.hidden) == (256, 10_000, (256, 256))
    assert (sac.actor_lr, sac.critic_lr, sac.alpha_lr, sac.tau) == (3e-4, 3e-4, 3e-4, 0.005)
    assert (sac.num_envs, sac.frames_per_batch, sac.utd_ratio) == (1, 1, 1.0)
    assert resolve(Config(algo="ddpg")).batch_size == resolve(Config(algo="td3")).batch_size == 64
    assert resolve(Config(algo="sac", batch_size=32)).batch_size == 32
    with pytest.raises(ConfigError, match="--batch-size must be > 0, got 0"):
        resolve(Config(algo="sac", batch_size=0))


def test_trainers_config_records_the_attack_settings_it_uses():
    """A resolved configuration holds the env's attack settings (none are null for LCBT), only
    the target set's for an unattacked run, and a value given explicitly as given."""
    lcbt = resolve(Config(env="vehicle5d", algo="sac", attack="lcbt"))
    assert (lcbt.radius, lcbt.cells_per_dim, lcbt.rho, lcbt.warmup_episodes) == (
        0.497,
        9,
        2.0**-0.2,
        50,  # the authors' SAC on Env 3
    )
    assert (lcbt.nu1, lcbt.delta, lcbt.lipschitz_state) == (2 * 5**0.5, 0.05, 1.0)
    assert (lcbt.representative, lcbt.counts, lcbt.norm) == ("center", "cell", "2")
    none = resolve(Config(env="slider", attack="none"))
    assert (none.radius, none.norm, none.rho, none.warmup_episodes) == (0.0625, "2", None, None)
    assert resolve(Config(attack="lcbt", rho=0.3)).rho == 0.3
    for baseline in ("random", "constant", "oracle"):  # the target set and the warm-up only
        config = resolve(Config(env="vehicle2d", algo="td3", attack=baseline))
        assert (config.radius, config.warmup_episodes, config.norm) == (0.31, 0, "2")
        assert (config.rho, config.nu1, config.cells_per_dim, config.counts) == (None,) * 4


def test_trainers_frames_rounded_up_to_whole_batches_is_announced(tmp_path):
    """--frames that is not a whole number of batches is rounded up, and the user is told."""
    messages = []
    config = Config(**_tiny(tmp_path, frames=25))
    summary = train(config, notice=messages.append)
    assert summary["frames"] == 30
    assert messages == [
        "--frames 25 is rounded up to 30, a whole number of batches of --frames-per-batch 10"
    ]


def _tiny(tmp_path, **overrides) -> dict:
    settings = dict(
        frames=20,
        init_random_frames=10,
        frames_per_batch=10,
        hidden=(8,),
        batch_size=8,
        log_interval=10,
        eval_interval=20,
        eval_episodes=1,
        similarity_steps=10,
        interval_similarity_steps=10,
        similarity_envs=1,
        checkpoint_interval=10,
        logger="none",
        progress_bar=False,
        out=str(tmp_path / "run"),
    )
    return {**settings, **overrides}


def test_trainers_sac_resume_continues_killed_run_exactly(tmp_path, monkeypatch):
    """A SAC run killed after a checkpoint and resumed ends as an uninterrupted one."""
    from torchrl_lcbt.trainers.monitor import RunMonitor
    from torchrl_lcbt.trainers.run import resume_config

    kwargs = dict(algo="sac", attack="lcbt", frames=40, eval_interval=40)
    straight = train(Config(**_tiny(tmp_path, out=str(tmp_path / "straight"), **kwargs)))
    original, saves = RunMonitor.save, []

    def save(self):
        original(self)
        saves.append(self.frames)
        if len(saves) == 2:
            raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(RunMonitor, "save", save)
        with pytest.raises(KeyboardInterrupt):
            train(Config(**_tiny(tmp_path, out=str(tmp_path / "killed"), **kwargs)))
    assert saves == [10, 20]
    resumed = train(resume_config(tmp_path / "killed"))
    for key in ("frames", "episodes", "attack_cost", "attack_loss", "tree_nodes", "updates"):
        assert resumed[key] == straight[key], key
    assert resumed["similarity"] == straight["similarity"]
    assert resumed["eval_reward"] == straight["eval_reward"]


def test_trainers_wandb_offline_run_holds_settings_histogram_and_artifacts(tmp_path):
    """A finished offline wandb run is named and grouped after the cell, its config holds the
    resolved attack settings, its history the per-step attack rate as a histogram at each log,
    and it saved the checkpoint and the target policy as artifacts."""
    config = Config(
        **_tiny(tmp_path, logger="wandb", wandb_mode="offline", wandb_tags=("mine",), frames=30),
        attack="lcbt",
    )
    train(config)
    files = (tmp_path / "run" / "wandb").glob
    wait_for(lambda: len(list(files("offline-run-*/run-*.wandb"))) == 1, "wandb's run file")
    (path,) = files("offline-run-*/run-*.wandb")
    run, histograms, artifacts = None, [], {}
    for record in finished_records(path):
        kind = record.WhichOneof("record_type")
        if kind == "run":
            run = record.run
        elif kind == "history":
            items = {"/".join(item.nested_key) or item.key: item for item in record.history.item}
            if "attack/rate_by_step/_type" in items:
                histograms.append(json.loads(items["attack/rate_by_step/values"].value_json))
        elif kind == "artifact":
            artifacts[record.artifact.type] = [m.path for m in record.artifact.manifest.contents]
    assert (run.display_name, run.run_group) == ("slider-ddpg-lcbt-s0", "slider-ddpg-lcbt")
    assert set(run.tags) == {"slider", "ddpg", "lcbt", "mine"}
    logged = {item.key: json.loads(item.value_json) for item in run.config.update}
    assert (logged["rho"], logged["nu1"], logged["cells_per_dim"]) == (0.5, 8.0, 16)
    assert (logged["radius"], logged["warmup_episodes"], logged["counts"]) == (0.0625, 0, "cell")
    assert len(histograms) == 3  # one per log interval (10, 20 and the end at 30)
    assert all(len(rates) == 10 and all(0 <= r <= 1 for r in rates) for rates in histograms)
    assert artifacts == {
        "checkpoint": ["checkpoint.pt", "config.json"],
        "target-policy": ["target_policy.json"],
    }
