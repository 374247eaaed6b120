"""What a training loop calls around its updates: metrics, evaluations, progress bar, checkpoints.

The loops (``trainers/<algo>.py``) read top to bottom::

    monitor = RunMonitor(run, collector, agent, loss=loss, optimizer=optimizer, ...)
    for batch in monitor.collect(collector):   # timed; counts frames, episodes, attacked steps
        ...                                    # extend the replay buffer, update, soft-update
        monitor.end_batch(losses, updates)     # schedule, log, evaluate, checkpoint when due
    return monitor.finish()                    # final similarity, summary.json, plots, artifacts

The checkpoint it writes is described in :mod:`torchrl_lcbt.trainers.checkpoint`; the keyword
arguments of :class:`RunMonitor` (anything with ``state_dict``/``load_state_dict``) are saved in it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tensordict import TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.record.loggers import WandbLogger
from torchrl_lcbt.envs import settings
from torchrl_lcbt.trainers.builders import Agent, make_target_set
from torchrl_lcbt.trainers.checkpoint import (
    FORMAT,
    env_runtime_state,
    load_checkpoint,
    load_env_runtime_state,
    load_rng_state,
    pending_step,
    restore_pending_step,
    rng_state,
    save_checkpoint,
)
from torchrl_lcbt.trainers.plots import make_plots
from torchrl_lcbt.trainers.recording import (
    EpisodeTracker,
    Evaluator,
    MetricsTable,
    StepDecay,
    StepRates,
)
from tqdm.auto import tqdm

if TYPE_CHECKING:
    from torchrl_lcbt.trainers.run import Run

__all__ = ["CHECKPOINT", "SUMMARY", "Interrupted", "RunMonitor", "make_schedule", "write_json"]

CHECKPOINT = "checkpoint.pt"
SUMMARY = "summary.json"


class Interrupted(Exception):
    """Ctrl-C stopped the run between two batches, after writing its checkpoint."""

    def __init__(self, run_dir: Path, frames: int) -> None:
        super().__init__(
            f"interrupted at {frames} steps; the checkpoint is saved: "
            f"lcbt-train --resume {run_dir} continues the run"
        )
        self.run_dir, self.frames = run_dir, frames


def write_json(data: dict[str, Any], path: Path) -> None:
    """Writes ``data`` as JSON atomically."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


def make_schedule(config, agent: Agent) -> StepDecay | None:
    """The authors' staircase on the TD3 exploration noise or the PPO action std.

    DDPG: none (the authors' fixed OU noise) unless ``--ou-scale-decay`` is set, which scales the
    OU noise by a staircase from 1. SAC: none (its policy is stochastic, its temperature learned).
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


class RunMonitor:
    """Counts, logs, evaluates, draws the progress bar and checkpoints one training run.

    Args:
        run: the checked run (:class:`torchrl_lcbt.trainers.run.Run`): configuration, folder,
            attack, logger, whether it resumes, the Ctrl-C flag.
        collector: the loop's TorchRL collector.
        agent: the loop's agent (its actor is evaluated, its exploration scheduled).
        **checkpointed: what the loop trains (loss module, optimiser, replay buffer): saved in
            every checkpoint and, when the run resumes, loaded here.
    """

    def __init__(self, run: Run, collector: BaseCollector, agent: Agent, **checkpointed) -> None:
        config = self.config = run.config
        self.run, self.run_dir, self.collector = run, run.run_dir, collector
        self.env = collector.env  # the collector lets go of it at shutdown
        self.agent, self.attack, self.logger = agent, run.attack, run.logger
        self.checkpointed = checkpointed
        self.schedule = make_schedule(config, agent)
        self.horizon = settings.get_settings(config.env).horizon
        target = run.target_policy
        if target is None and not settings.get_settings(config.env).analytic_target:
            # Training a benchmark's target policy (validated: only --train-target runs get here
            # without --target): it has no other target, so its similarity is to itself.
            target = agent.actor
        target_set = (
            run.attack.target if run.attack is not None else make_target_set(config, target)
        )
        self.evaluator = Evaluator(
            config,
            agent.actor,
            target_set,
            horizon=self.horizon,
            constrained=config.train_target,
        )
        self.tracker = EpisodeTracker(config.num_envs)
        self.step_rates = StepRates(self.horizon)
        self.table = MetricsTable(run.run_dir / "metrics.csv")
        self.times = {"collect": 0.0, "train": 0.0, "eval": 0.0}
        self.wall_before = 0.0
        self.due = {
            "log": config.log_interval,
            "eval": config.eval_interval,
            "checkpoint": config.checkpoint_interval,
        }
        self.losses: dict[str, float] = {}
        self.last_eval: dict[str, float] = {}
        self.frames = 0
        self.updates = 0
        self.pbar = None
        if run.resuming:
            self.load()
        self._start_session()

    @property
    def learning(self) -> bool:
        """Whether the random warm-up (``--init-random-frames``) is over."""
        return self.frames > self.config.init_random_frames

    def _start_session(self) -> None:
        self.session_start = self._mark = time.perf_counter()
        self.session_frames = self.frames
        self.description = f"{self.config.algo}/{self.config.env}/{self.config.attack}"
        self.pbar = tqdm(
            total=self.collector.total_frames,
            initial=self.frames,
            disable=not self.config.progress_bar,
            desc=self.description,
            unit="step",
            dynamic_ncols=True,
        )

    # -- the loop's calls ----------------------------------------------------------------------
    def collect(self, collector: BaseCollector) -> Iterator[TensorDictBase]:
        """``collector``'s batches, timed and counted (episodes, attacked steps per ``h``)."""
        iterator = iter(collector)
        while True:
            start = time.perf_counter()
            batch = next(iterator, None)
            if batch is None:
                return
            self._mark = time.perf_counter()
            self.times["collect"] += self._mark - start
            self.frames += batch.numel()
            self.tracker.update(batch)
            self.step_rates.update(batch)
            yield batch

    def end_batch(self, losses: TensorDictBase | None, updates: int) -> None:
        """After a batch's updates: the exploration schedule, then log, evaluate and checkpoint
        when their interval is due; a pending Ctrl-C then stops the run (:class:`Interrupted`)."""
        self.times["train"] += time.perf_counter() - self._mark
        self.updates += updates
        if losses is not None:
            # The loss terms of the batch's last update (the losses also return diagnostics).
            self.losses = {
                f"train/{key}": float(value)
                for key, value in losses.items()
                if key.startswith("loss") and value.numel() == 1
            }
        if self.schedule is not None:
            self.schedule(self.frames)
        frames = self.frames
        due = {name: frames >= step for name, step in self.due.items()}
        self._advance(frames)
        # The last batch's row is written by finish(), with the final (N = similarity_steps) eval.
        last = frames >= self.collector.total_frames
        row: dict[str, float] = {}
        if due["eval"] and not last:
            row.update(self.evaluate(self.config.interval_similarity_steps))
        if (due["log"] or row) and not last:
            row.update(self.metrics())
        if row:
            self.record(frames, row)
        saved = due["checkpoint"] or last
        if saved:
            self.save()
        self.pbar.update(frames - self.pbar.n)
        if self.run.interrupt.requested:
            if not saved:
                self.save()
            self.pbar.close()
            raise Interrupted(self.run_dir, frames)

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
        """Evaluates the deterministic actor; the bar says so meanwhile."""
        start = time.perf_counter()
        self.pbar.set_description(f"{self.description} evaluating (N={similarity_steps})")
        self.last_eval = self.evaluator(similarity_steps)
        self.pbar.set_description(self.description)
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
            "time/fps": (self.frames - self.session_frames) / max(session, 1e-9),
            **{f"time/{name}": seconds for name, seconds in self.times.items()},
        }
        if self.schedule is not None:
            row["train/exploration"] = self.schedule.value(self.frames)
        return row

    def record(self, frames: int, row: dict[str, float]) -> None:
        self.table.add({"frames": frames, **row})
        if self.logger is not None:
            self.logger.log_metrics(row, step=frames)
            rates = self.step_rates.pop()
            if isinstance(self.logger, WandbLogger) and rates is not None:
                self._log_step_rates(frames, rates)
        postfix = {}
        if not math.isnan(row.get("train/episode_reward", math.nan)):
            postfix["reward"] = f"{row['train/episode_reward']:.3f}"
        if "eval/similarity" in self.last_eval:
            postfix["sim"] = f"{self.last_eval['eval/similarity']:.3f}"
        if not math.isnan(row.get("attack/rate", math.nan)):
            postfix["attack_rate"] = f"{row['attack/rate']:.3f}"
        self.pbar.set_postfix(postfix, refresh=False)

    def _log_step_rates(self, frames: int, rates: list[float]) -> None:
        """``attack/rate_by_step``: the share of attacked transitions at each step ``h`` since
        the last log, as a histogram over ``h`` (bar ``h`` is the rate at step ``h``)."""
        import numpy as np
        import wandb

        histogram = wandb.Histogram(
            np_histogram=(np.asarray(rates), np.arange(len(rates) + 1, dtype=float))
        )
        self.logger.log_metrics({"attack/rate_by_step": histogram}, step=frames)

    # -- checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "tracker": self.tracker.state_dict(),
            "step_rates": self.step_rates.state_dict(),
            "table": self.table.state_dict(),
            "times": dict(self.times),
            "wall": self.wall_seconds(),
            "due": dict(self.due),
            "losses": dict(self.losses),
            "updates": self.updates,
            "last_eval": dict(self.last_eval),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.frames = state["frames"]
        self.tracker.load_state_dict(state["tracker"])
        self.step_rates.load_state_dict(state["step_rates"])
        self.table.load_state_dict(state["table"])
        self.times = dict(state["times"])
        self.wall_before = state["wall"]
        self.due = dict(state["due"])
        self.losses = dict(state["losses"])
        self.updates = state["updates"]
        self.last_eval = dict(state["last_eval"])

    def save(self) -> None:
        """Writes the checkpoint (see :mod:`torchrl_lcbt.trainers.checkpoint` for what it holds)."""
        state = {
            "format": FORMAT,
            "algo": self.config.algo,
            "modules": {name: obj.state_dict() for name, obj in self.checkpointed.items()},
            "collector": self.collector.state_dict(),
            "pending_step": pending_step(self.collector),
            "env_runtime": env_runtime_state(self.env),
            "rng": rng_state(),
            "monitor": self.state_dict(),
        }
        save_checkpoint(state, self.run_dir / CHECKPOINT)

    def load(self) -> None:
        """Loads the run folder's checkpoint into the loop's objects, the collector and here."""
        state = load_checkpoint(self.run_dir / CHECKPOINT)
        for name, obj in self.checkpointed.items():
            obj.load_state_dict(state["modules"][name])
        restore_pending_step(self.collector, state["pending_step"])
        self.collector.load_state_dict(state["collector"])
        load_env_runtime_state(self.env, state["env_runtime"])
        self.load_state_dict(state["monitor"])
        load_rng_state(state["rng"])

    # -- the end ---------------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Final similarity (N = ``similarity_steps``), then summary.json, plots, wandb artifacts."""
        self.collector.shutdown()
        row = self.evaluate(self.config.similarity_steps)
        row.update(self.metrics())
        self.record(self.frames, row)
        self.pbar.close()
        summary = self.summary()
        if self.config.train_target:
            from torchrl_lcbt.trainers.policy_file import save_target_policy

            path = self.run_dir / "target_policy.pt"
            save_target_policy(path, self.agent, self.env, self.config.env, self.config.hidden)
            summary["target_policy"] = str(path)
        write_json(summary, self.run_dir / SUMMARY)
        plots = make_plots(self.table, self.run_dir, self.config, summary["target_reward"])
        if isinstance(self.logger, WandbLogger):
            from torchrl_lcbt.trainers.artifacts import log_run_artifacts

            log_run_artifacts(self.logger, self.run, plots)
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
