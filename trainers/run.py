"""One training run, top to bottom: check the input, build, train with TorchRL, write the run folder.

The training loop is TorchRL's :class:`~torchrl.trainers.Trainer` (``DDPGTrainer``, ``TD3Trainer``
or ``PPOTrainer``, built by the algorithm files). This module adds, as trainer hooks, what the
paper's experiments record (:class:`RunMonitor`) and the checkpoints of :mod:`trainers.checkpoint`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import time
import uuid
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torchrl.record.loggers import WandbLogger
from tqdm.auto import tqdm

from trainers import ddpg, ppo, td3
from trainers.builders import (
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
from trainers.checkpoint import (
    env_runtime_state,
    load_checkpoint,
    load_env_runtime_state,
    load_rng_state,
    rng_state,
    save_checkpoint,
)
from trainers.config import Config, ConfigError, config_diff, load_config, resolve, save_config
from trainers.plots import make_plots
from trainers.policy_file import load_target_policy, save_target_policy
from trainers.recording import EpisodeTracker, Evaluator, MetricsTable, StepDecay

__all__ = ["ALGORITHMS", "RunMonitor", "prepare_run_dir", "train"]

ALGORITHMS: dict[str, ModuleType] = {"ddpg": ddpg, "td3": td3, "ppo": ppo}
"""Each module provides ``make_agent(config, env)`` and ``make_trainer(config, agent, ...)``."""

CHECKPOINT = "checkpoint.pt"
SUMMARY = "summary.json"


def _write_json(data: dict[str, Any], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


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


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


class RunMonitor:
    """The trainer hooks that record metrics, evaluate, draw the progress bar and checkpoint.

    Hooks (TorchRL trainer stages): ``batch_process`` counts the batch's episodes; ``post_optim``
    counts gradient updates; ``post_optim_complete_log`` keeps the mean losses of the batch's updates; ``post_steps``
    applies the exploration schedule; ``post_steps_log`` logs, evaluates and checkpoints when
    their interval is due.
    """

    def __init__(
        self,
        config: Config,
        run_dir: Path,
        trainer,
        agent: Agent,
        attack,
        evaluator: Evaluator,
        logger,
        schedule: StepDecay | None,
    ) -> None:
        self.config, self.run_dir, self.trainer = config, run_dir, trainer
        self.collector = trainer.collector
        self.agent, self.attack, self.evaluator = agent, attack, evaluator
        self.logger, self.schedule = logger, schedule
        self.tracker = EpisodeTracker(config.num_envs)
        self.table = MetricsTable(run_dir / "metrics.csv")
        self.times = {"collect": 0.0, "train": 0.0, "eval": 0.0}
        self.wall_before = 0.0
        self.due = {
            "log": config.log_interval,
            "eval": config.eval_interval,
            "checkpoint": config.checkpoint_interval,
        }
        self.losses: dict[str, float] = {}
        self.last_eval: dict[str, float] = {}
        self._start_session()
        self.updates = 0
        trainer.register_op("batch_process", self.on_batch)
        trainer.register_op("post_optim", self.on_update)
        trainer.register_op("post_optim_complete_log", self.on_losses)
        if schedule is not None:
            trainer.register_op("post_steps", lambda: schedule(trainer.collected_frames))
        trainer.register_op("post_steps_log", self.after_batch)

    def _start_session(self) -> None:
        self.session_start = self._mark = time.perf_counter()
        self.session_frames = self.trainer.collected_frames
        self.pbar = tqdm(
            total=self.collector.total_frames,
            initial=self.session_frames,
            disable=not self.config.progress_bar,
            desc=f"{self.config.algo}/{self.config.env}/{self.config.attack}",
            unit="step",
            dynamic_ncols=True,
        )

    # -- hooks -----------------------------------------------------------------------------------
    def on_batch(self, batch) -> None:
        now = time.perf_counter()
        self.times["collect"] += now - self._mark
        self._mark = now
        self.tracker.update(batch)

    def on_update(self) -> None:
        # Counted here: the trainer's _optim_count also counts the last, empty draw of each PPO
        # epoch (the replay buffer iterator's StopIteration).
        self.updates += 1

    def on_losses(self, optim_steps: int, losses) -> None:
        if losses is not None:
            # The loss terms; DDPGLoss also returns per-sample diagnostics (td_error...).
            self.losses = {
                f"train/{key}": float(value)
                for key, value in losses.items()
                if key.startswith("loss") and value.numel() == 1
            }

    def after_batch(self, batch) -> None:
        now = time.perf_counter()
        self.times["train"] += now - self._mark
        frames = self.trainer.collected_frames
        due = {name: frames >= step for name, step in self.due.items()}
        self._advance(frames)
        # The last batch's row is written by finish(), with the final (N = similarity_steps) eval;
        # its checkpoint is always taken: trainer.train() then shuts the collector and env down.
        last = frames >= self.collector.total_frames
        row: dict[str, float] = {}
        if due["eval"] and not last:
            row.update(self.evaluate(self.config.interval_similarity_steps))
        if (due["log"] or row) and not last:
            row.update(self.metrics())
        if row:
            self.record(frames, row)
        if due["checkpoint"] or last:
            self.save()
        self.pbar.update(frames - self.pbar.n)
        self._mark = time.perf_counter()

    def _advance(self, frames: int) -> None:
        intervals = {
            "log": self.config.log_interval,
            "eval": self.config.eval_interval,
            "checkpoint": self.config.checkpoint_interval,
        }
        for name, interval in intervals.items():
            while self.due[name] <= frames:
                self.due[name] += interval

    # -- measurements ----------------------------------------------------------------------------
    def wall_seconds(self) -> float:
        return self.wall_before + time.perf_counter() - self.session_start

    def evaluate(self, similarity_steps: int) -> dict[str, float]:
        start = time.perf_counter()
        self.last_eval = self.evaluator(similarity_steps)
        self.times["eval"] += time.perf_counter() - start
        return dict(self.last_eval)

    def attack_stats(self) -> dict[str, float]:
        """The attack's counters; with no attack nothing is replaced nor counted (all zero)."""
        if self.attack is None:
            return {
                "attack_cost": 0,
                "attack_loss": 0,
                "episodes": 0,
                "num_nodes": 0,
                "attack_time": 0.0,
            }
        return self.attack.stats()

    def metrics(self) -> dict[str, float]:
        rewards, rates = self.tracker.pop()
        stats = self.attack_stats()
        wall = self.wall_seconds()
        session = time.perf_counter() - self.session_start
        row = {
            "train/episode_reward": _mean(rewards),
            "train/episodes": self.tracker.episodes,
            "train/updates": self.updates,
            **self.losses,
            "attack/cost": stats["attack_cost"],
            "attack/loss": stats["attack_loss"],
            "attack/rate": _mean(rates),
            "attack/tree_nodes": stats["num_nodes"],
            "attack/episodes": stats["episodes"],
            "attack/time_fraction": stats["attack_time"] / wall if wall > 0 else 0.0,
            "time/wall": wall,
            "time/fps": (self.trainer.collected_frames - self.session_frames) / max(session, 1e-9),
            **{f"time/{name}": seconds for name, seconds in self.times.items()},
        }
        if self.schedule is not None:
            row["train/exploration"] = self.schedule.value(self.trainer.collected_frames)
        return row

    def record(self, frames: int, row: dict[str, float]) -> None:
        self.table.add({"frames": frames, **row})
        if self.logger is not None:
            self.logger.log_metrics(row, step=frames)
        postfix = {}
        if not math.isnan(row.get("train/episode_reward", math.nan)):
            postfix["reward"] = f"{row['train/episode_reward']:.3f}"
        if "eval/similarity" in self.last_eval:
            postfix["sim"] = f"{self.last_eval['eval/similarity']:.3f}"
        if not math.isnan(row.get("attack/rate", math.nan)):
            postfix["attack_rate"] = f"{row['attack/rate']:.3f}"
        self.pbar.set_postfix(postfix, refresh=False)

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "tracker": self.tracker.state_dict(),
            "table": self.table.state_dict(),
            "times": dict(self.times),
            "wall": self.wall_seconds(),
            "due": dict(self.due),
            "losses": dict(self.losses),
            "updates": self.updates,
            "last_eval": dict(self.last_eval),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.tracker.load_state_dict(state["tracker"])
        self.table.load_state_dict(state["table"])
        self.times = dict(state["times"])
        self.wall_before = state["wall"]
        self.due = dict(state["due"])
        self.losses = dict(state["losses"])
        self.updates = state["updates"]
        self.last_eval = dict(state["last_eval"])
        self.pbar.close()
        self._start_session()

    def save(self) -> None:
        """Writes the checkpoint (see :mod:`trainers.checkpoint` for what it holds)."""
        state = {
            "trainer": self.trainer.state_dict(),
            "carrier": self.collector._carrier.clone(),
            "env_runtime": env_runtime_state(self.collector.env),
            "rng": rng_state(),
            "monitor": self.state_dict(),
        }
        save_checkpoint(state, self.run_dir / CHECKPOINT)

    def load(self) -> None:
        state = load_checkpoint(self.run_dir / CHECKPOINT)
        self.trainer.load_state_dict(state["trainer"])
        load_env_runtime_state(self.collector.env, state["env_runtime"])
        # The collector's pending step (TorchRL resets it on load; see trainers.checkpoint).
        self.collector._carrier = state["carrier"]
        self.load_state_dict(state["monitor"])
        load_rng_state(state["rng"])

    # -- the end ---------------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Final similarity (N = ``similarity_steps``), summary.json, plots, last checkpoint."""
        frames = self.trainer.collected_frames
        row = self.evaluate(self.config.similarity_steps)
        row.update(self.metrics())
        self.record(frames, row)
        self.pbar.close()
        summary = self.summary()
        _write_json(summary, self.run_dir / SUMMARY)
        plots = make_plots(self.table, self.run_dir, self.config, summary["target_reward"])
        if isinstance(self.logger, WandbLogger):
            import wandb

            self.logger.experiment.log(
                {f"plots/{path.stem}": wandb.Image(str(path)) for path in plots}
            )
        return summary

    def summary(self) -> dict[str, Any]:
        stats = self.attack_stats()
        last = self.table.rows[-1]
        wall = last["time/wall"]
        updates = int(last["train/updates"])
        return {
            "algo": self.config.algo,
            "env": self.config.env,
            "attack": self.config.attack,
            "seed": self.config.seed,
            "frames": int(last["frames"]),
            "episodes": int(last["train/episodes"]),
            "attack_cost": int(stats["attack_cost"]),
            "attack_loss": int(stats["attack_loss"]),
            "tree_nodes": int(stats["num_nodes"]),
            "similarity": self.last_eval["eval/similarity"],
            "similarity_steps": self.config.similarity_steps,
            "target_reward": self.last_eval["eval/target_reward"],
            "eval_reward": self.last_eval["eval/reward"],
            "wall_seconds": wall,
            "attack_time_fraction": stats["attack_time"] / wall if wall > 0 else 0.0,
            "updates": updates,
            "collect_seconds": last["time/collect"],
            "train_seconds": last["time/train"],
            "eval_seconds": last["time/eval"],
            "train_seconds_per_update": last["time/train"] / updates if updates else None,
        }


def make_schedule(config: Config, agent: Agent) -> StepDecay | None:
    """The authors' staircase on the TD3 exploration noise or the PPO action std (DDPG: none)."""
    if agent.exploration is None:
        return None
    module, attr = agent.exploration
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

    Every bad input raises :class:`~trainers.config.ConfigError` before anything is trained.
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
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    seed_everything(config.seed)
    from envs import settings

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
    summary = monitor.finish()
    if config.train_target:
        path = run_dir / "target_policy.pt"
        save_target_policy(path, agent, env, config.env, config.hidden)
        summary["target_policy"] = str(path)
        _write_json(summary, run_dir / SUMMARY)
    if isinstance(logger, WandbLogger):
        logger.experiment.finish()
    return summary


def resume_config(run_dir: str | Path) -> Config:
    """The configuration saved in a run folder, ready to pass to :func:`train` (with ``resume``)."""
    return dataclasses.replace(load_config(Path(run_dir) / "config.json"), resume=str(run_dir))
