"""The trainer hooks of a run: metrics, evaluations, progress bar, checkpoints and the summary.

:class:`RunMonitor` registers itself on TorchRL's :class:`~torchrl.trainers.Trainer`; the
checkpoint it writes is described in :mod:`torchrl_lcbt.trainers.checkpoint`.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from torchrl.record.loggers import Logger, WandbLogger
from torchrl.trainers import Trainer
from torchrl_lcbt.trainers.builders import Agent
from torchrl_lcbt.trainers.checkpoint import (
    env_runtime_state,
    load_checkpoint,
    load_env_runtime_state,
    load_rng_state,
    rng_state,
    save_checkpoint,
)
from torchrl_lcbt.trainers.config import Config
from torchrl_lcbt.trainers.plots import make_plots
from torchrl_lcbt.trainers.recording import EpisodeTracker, Evaluator, MetricsTable, StepDecay
from tqdm.auto import tqdm

from torchrl_lcbt import ActionAttack

__all__ = ["CHECKPOINT", "SUMMARY", "RunMonitor", "write_json"]

CHECKPOINT = "checkpoint.pt"
SUMMARY = "summary.json"


def write_json(data: dict[str, Any], path: Path) -> None:
    """Writes ``data`` as JSON atomically."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


class RunMonitor:
    """The trainer hooks that record metrics, evaluate, draw the progress bar and checkpoint.

    Hooks (TorchRL trainer stages): ``batch_process`` counts the batch's episodes; ``post_optim``
    counts gradient updates; ``post_optim_complete_log`` keeps the mean losses of the batch's
    updates; ``post_steps`` applies the exploration schedule; ``post_steps_log`` logs, evaluates
    and checkpoints when their interval is due.
    """

    def __init__(
        self,
        config: Config,
        run_dir: Path,
        trainer: Trainer,
        agent: Agent,
        attack: ActionAttack | None,
        evaluator: Evaluator,
        logger: Logger | None,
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
        self.updates = 0
        self._start_session()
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
        """Writes the checkpoint (see :mod:`torchrl_lcbt.trainers.checkpoint` for what it holds)."""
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
    def finish(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Final similarity (N = ``similarity_steps``), then summary.json (plus ``extra``), plots."""
        frames = self.trainer.collected_frames
        row = self.evaluate(self.config.similarity_steps)
        row.update(self.metrics())
        self.record(frames, row)
        self.pbar.close()
        summary = {**self.summary(), **(extra or {})}
        write_json(summary, self.run_dir / SUMMARY)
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
