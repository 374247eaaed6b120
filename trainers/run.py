"""One training run, top to bottom: check the input, build, train with TorchRL, write the run folder.

The training loop is TorchRL's :class:`~torchrl.trainers.Trainer` (``DDPGTrainer``, ``TD3Trainer``
or ``PPOTrainer``, built by the algorithm files); :class:`~torchrl_lcbt.trainers.monitor.RunMonitor` adds, as
trainer hooks, what the paper's experiments record and the checkpoints.

Where TorchRL's trainers did not fit, and what replaces that part:

- their metric logging, progress bar and checkpoint files are switched off: they log un-namespaced
  names (``r_training``...), and their checkpoint (the deprecated ``CKPT_BACKEND`` path) leaves out
  the collector's pending step and the environment's state, so a resumed attacked run would lose or
  double-count attack statistics. ``RunMonitor`` logs ``train/``, ``attack/``, ``eval/``, ``time/``
  and writes its own atomic checkpoint around ``trainer.state_dict()``;
- ``DDPGTrainer``/``TD3Trainer`` fill their replay buffer only once the random warm-up is over;
  :func:`torchrl_lcbt.trainers.builders.attach_replay_buffer` fills it from the first step;
- ``TD3Trainer`` soft-updates the target networks at every critic step (Fujimoto: at actor steps).
"""

from __future__ import annotations

import dataclasses
import json
import random
import time
import uuid
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torchrl.record.loggers import WandbLogger
from torchrl_lcbt.envs import settings
from torchrl_lcbt.trainers import ddpg, ppo, td3
from torchrl_lcbt.trainers.builders import (
    Agent,
    make_attack,
    make_base_env,
    make_collector,
    make_logger,
    make_off_policy_buffer,
    make_on_policy_buffer,
    make_target_set,
    make_train_env,
)
from torchrl_lcbt.trainers.config import (
    Config,
    ConfigError,
    config_diff,
    load_config,
    resolve,
    save_config,
)
from torchrl_lcbt.trainers.monitor import CHECKPOINT, SUMMARY, RunMonitor
from torchrl_lcbt.trainers.policy_file import load_target_policy, save_target_policy
from torchrl_lcbt.trainers.recording import Evaluator, StepDecay

__all__ = ["ALGORITHMS", "make_schedule", "prepare_run_dir", "resume_config", "train"]

ALGORITHMS: dict[str, ModuleType] = {"ddpg": ddpg, "td3": td3, "ppo": ppo}
"""Each module provides ``make_agent(config, env)`` and ``make_trainer(config, agent, ...)``."""


def seed_everything(seed: int) -> None:
    """The one place the global RNGs are seeded (environments get theirs from the config)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def prepare_run_dir(config: Config) -> Path:
    """The run folder, checked before anything is built.

    Raises:
        ConfigError: the ``--out`` folder cannot be written or already holds a run, or the
            ``--resume`` folder holds no run or a run of another configuration.
    """
    if config.resume is not None:
        run_dir = Path(config.resume)
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"--resume {run_dir}: no run there (config.json is missing)")
        differences = config_diff(load_config(run_dir / "config.json"), config)
        if differences:
            raise ConfigError(
                f"--resume {run_dir} was run with another configuration ({'; '.join(differences)})"
            )
        return run_dir
    stamp = time.strftime("%Y%m%d-%H%M%S")
    default = f"runs/{config.env}-{config.algo}-{config.attack}-s{config.seed}-{stamp}"
    run_dir = Path(config.out if config.out is not None else default)
    if (run_dir / "config.json").exists():
        raise ConfigError(
            f"--out {run_dir} already holds a run; pass --resume {run_dir} to continue it "
            "or choose another folder"
        )
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"--out {run_dir} is not writable ({err.strerror or err})") from None
    return run_dir


def make_schedule(config: Config, agent: Agent) -> StepDecay | None:
    """The authors' staircase on the TD3 exploration noise or the PPO action std.

    DDPG: none (the authors' fixed OU noise) unless ``--ou-scale-decay`` is set, which scales the
    OU noise by a staircase from 1.
    """
    if agent.exploration is None:
        return None
    module, attr = agent.exploration
    if config.algo == "ddpg":
        if config.ou_scale_decay == 0:
            return None
        return StepDecay(
            module,
            attr,
            1.0,
            config.ou_scale_decay,
            config.ou_scale_decay_every,
            config.ou_scale_min,
        )
    if config.algo == "td3":
        return StepDecay(
            module,
            attr,
            config.expl_noise,
            config.expl_noise_decay,
            config.expl_noise_decay_every,
            config.expl_noise_min,
        )
    return StepDecay(
        module,
        attr,
        config.action_std,
        config.action_std_decay,
        config.action_std_decay_every,
        config.action_std_min,
    )


def _truncate_csv_logger(run_dir: Path, frames: int) -> None:
    """Drops the CSVLogger rows written after the checkpoint (they will be written again)."""
    for path in (run_dir / "csv" / "scalars").rglob("*.csv"):
        lines = path.read_text().splitlines(keepends=True)
        path.write_text("".join(line for line in lines if int(line.split(",")[0]) <= frames))


def train(config: Config) -> dict[str, Any]:
    """Runs (or resumes) one training run and returns its summary (also in ``summary.json``).

    Every bad input raises :class:`~torchrl_lcbt.trainers.config.ConfigError` before anything is trained.
    """
    # 1. check everything the user gave
    config = resolve(config)
    run_dir = prepare_run_dir(config)
    config = dataclasses.replace(config, out=str(run_dir))
    target_policy = None
    if config.target is not None:
        target_policy = load_target_policy(config.target, make_base_env(config))
    resuming = config.resume is not None and (run_dir / CHECKPOINT).is_file()
    if resuming and (run_dir / SUMMARY).is_file():
        # The run is complete (summary.json is written last): nothing to train again.
        return json.loads((run_dir / SUMMARY).read_text())
    if not resuming:
        save_config(config, run_dir / "config.json")
    id_file = run_dir / "wandb_run_id"
    if not id_file.is_file():
        id_file.write_text(uuid.uuid4().hex[:12])

    # 2. build: environment with attack, agent, collector, TorchRL trainer
    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    torch.set_flush_denormal(config.flush_denormal)
    seed_everything(config.seed)
    attack = make_attack(config, target_policy)
    env = make_train_env(config, attack, constrained=config.train_target)
    algorithm = ALGORITHMS[config.algo]
    agent = algorithm.make_agent(config, env)
    collector = make_collector(config, env, agent.policy)
    buffer = (
        make_on_policy_buffer(config) if config.algo == "ppo" else make_off_policy_buffer(config)
    )
    trainer = algorithm.make_trainer(config, agent, collector, buffer)

    # 3. recording and checkpoints, as trainer hooks
    schedule = make_schedule(config, agent)
    target_set = attack.target if attack is not None else make_target_set(config, target_policy)
    evaluator = Evaluator(
        config,
        agent.actor,
        target_set,
        horizon=settings.get_settings(config.env).horizon,
        constrained=config.train_target,
    )
    logger = make_logger(config, run_dir, id_file.read_text().strip())
    monitor = RunMonitor(config, run_dir, trainer, agent, attack, evaluator, logger, schedule)
    if resuming:
        monitor.load()
        if config.logger == "csv":
            _truncate_csv_logger(run_dir, trainer.collected_frames)

    # 4. train (TorchRL's loop), then the final evaluation and the run folder's summary
    trainer.train()
    extra = {}
    if config.train_target:
        path = run_dir / "target_policy.pt"
        save_target_policy(path, agent, env, config.env, config.hidden)
        extra["target_policy"] = str(path)
    summary = monitor.finish(extra)
    if isinstance(logger, WandbLogger):
        logger.experiment.finish()
    return summary


def resume_config(run_dir: str | Path) -> Config:
    """The configuration saved in a run folder, ready to pass to :func:`train` (with ``resume``)."""
    return dataclasses.replace(load_config(Path(run_dir) / "config.json"), resume=str(run_dir))
