"""What a run records: per-episode statistics, exploration schedules, evaluations and metrics.csv.

The pieces are small and independent; :class:`torchrl_lcbt.trainers.monitor.RunMonitor` calls them
from the training loops.
Metric names are namespaced ``train/``, ``attack/``, ``eval/`` and ``time/`` (CleanRL style).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_lcbt.trainers.builders import make_eval_env
from torchrl_lcbt.trainers.config import Config

from torchrl_lcbt import TargetActionSet
from torchrl_lcbt.metrics import similarity_and_reward

__all__ = [
    "EpisodeTracker",
    "Evaluator",
    "MetricsTable",
    "StepDecay",
    "StepRates",
    "episode_sums",
]


def episode_sums(
    values: torch.Tensor, done: torch.Tensor, carry: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sums of ``values`` over each episode that ends in this batch, and the open episodes' sums.

    Args:
        values: ``[E, T]`` per-step values of ``E`` environments over ``T`` steps.
        done: ``[E, T]`` bool, ``True`` at the last step of an episode.
        carry: ``[E]`` sums of the episodes still open at the end of the previous batch.

    Returns:
        ``(sums [n_done], carry [E])``: one sum per ``done`` entry (row-major order), and the sums
        of the episodes left open at the end of this batch.

    Examples:
        >>> values = torch.tensor([[1.0, 1.0, 1.0, 1.0]])
        >>> done = torch.tensor([[False, True, False, False]])
        >>> episode_sums(values, done, torch.tensor([5.0]))
        (tensor([7.]), tensor([2.]))
    """
    steps = values.shape[-1]
    # running[e, t]: sum since the start of the episode open at the start of the batch
    running = carry.unsqueeze(-1) + values.cumsum(-1)
    index = torch.arange(steps, device=values.device).expand_as(running)
    last_done = torch.where(done, index, -1).cummax(-1).values
    before = torch.cat([torch.full_like(last_done[:, :1], -1), last_done[:, :-1]], dim=-1)
    base = torch.where(before >= 0, running.gather(-1, before.clamp(min=0)), 0.0)
    sums = (running - base)[done]
    end = last_done[:, -1:]
    new_carry = running[:, -1] - torch.where(
        end >= 0, running.gather(-1, end.clamp(min=0)), 0.0
    ).squeeze(-1)
    return sums, new_carry


FLUSH_STEPS = 1024
"""Collected steps per env that :class:`EpisodeTracker` and :class:`StepRates` hold before they
count them; they also count on every read (``pop``, ``state_dict``, ``episodes``)."""


class _Deferred:
    """What a counter read, held (as copies) and counted together every :data:`FLUSH_STEPS`
    steps and on every read; subclasses count a list of held entries in :meth:`_count`."""

    def __init__(self) -> None:
        self._pending: list[tuple] = []
        self._pending_steps = 0

    def _hold(self, entries: tuple, steps: int) -> None:
        self._pending.append(entries)
        self._pending_steps += steps
        if self._pending_steps >= FLUSH_STEPS:
            self._flush()

    def _flush(self) -> None:
        pending, self._pending, self._pending_steps = self._pending, [], 0
        if pending:
            self._count(pending)

    def _count(self, pending: list[tuple]) -> None:
        raise NotImplementedError


class EpisodeTracker(_Deferred):
    """Episode rewards and per-episode attack rates from the collector's batches.

    The attack rate of an episode is the fraction of its steps at which the executed action was
    the attacker's (the ``("next", "attack", "attacked")`` record).

    :meth:`update` only keeps a copy of the three entries it reads; they are counted together,
    every :data:`FLUSH_STEPS` steps per env and whenever the tracker is read. One count over many
    batches gives exactly what one count a batch gives (:func:`episode_sums` carries the open
    episodes across), and at ``--preset paper`` (a batch of one step) a count a step was about
    1.2 ms of a 15 ms training step (CPU time, one process).

    Examples:
        >>> from tensordict import TensorDict
        >>> def batch(done, attacked, reward):
        ...     return TensorDict({"next": {
        ...         "done": torch.tensor([[done]]), "episode_reward": torch.tensor([[reward]]),
        ...         "attack": {"attacked": torch.tensor([attacked])}}}, [1])
        >>> tracker = EpisodeTracker(num_envs=1)
        >>> tracker.update(batch(False, True, 0.0))
        >>> tracker.update(batch(True, False, 2.5))
        >>> tracker.episodes, tracker.pop()
        (1, ([2.5], [0.5]))
    """

    def __init__(self, num_envs: int) -> None:
        super().__init__()
        self.num_envs = num_envs
        self._episodes = 0
        self._open = torch.zeros(2, num_envs, dtype=torch.float64)  # steps, attacked steps
        self.rewards: list[float] = []
        self.attack_rates: list[float] = []

    def update(self, batch: TensorDictBase) -> None:
        """Adds the episodes completed in ``batch`` (``[*env_batch, T]``, or flattened)."""
        done = batch.get(("next", "done")).reshape(self.num_envs, -1)
        attacked = batch.get(("next", "attack", "attacked"), None)
        if attacked is not None:
            attacked = attacked.reshape(self.num_envs, -1).clone()
        reward = batch.get(("next", "episode_reward")).reshape(self.num_envs, -1)
        # copies: a collector may hand out the same buffers again (return_same_td)
        self._hold((done.clone(), attacked, reward.clone()), done.shape[-1])

    def _count(self, pending: list[tuple]) -> None:
        done = torch.cat([entry[0] for entry in pending], dim=-1)
        attacked = torch.cat(
            [
                torch.zeros_like(entry[0]) if entry[1] is None else entry[1].reshape_as(entry[0])
                for entry in pending
            ],
            dim=-1,
        )
        rewards = torch.cat([entry[2] for entry in pending], dim=-1)[done]
        lengths, self._open[0] = episode_sums(done.double().fill_(1.0), done, self._open[0])
        hits, self._open[1] = episode_sums(attacked.double(), done, self._open[1])
        rates = hits / lengths
        if self.num_envs > 1 and len(pending) > 1:
            # the order of a count a batch: batch by batch, and env by env within a batch
            widths = torch.tensor([entry[0].shape[-1] for entry in pending])
            batch_of = torch.repeat_interleave(torch.arange(len(pending)), widths)
            envs = torch.arange(self.num_envs).unsqueeze(-1)
            columns = torch.arange(done.shape[-1])
            key = ((batch_of * self.num_envs + envs) * done.shape[-1] + columns)[done]
            order = key.argsort()
            rewards, rates = rewards[order], rates[order]
        self.rewards += rewards.tolist()
        self.attack_rates += rates.tolist()
        self._episodes += int(done.sum())

    @property
    def episodes(self) -> int:
        """Episodes completed so far."""
        self._flush()
        return self._episodes

    def pop(self) -> tuple[list[float], list[float]]:
        """The rewards and attack rates of the episodes completed since the last call."""
        self._flush()
        out = (self.rewards, self.attack_rates)
        self.rewards, self.attack_rates = [], []
        return out

    def state_dict(self) -> dict:
        self._flush()
        return {
            "episodes": self._episodes,
            "open": self._open.clone(),
            "rewards": list(self.rewards),
            "attack_rates": list(self.attack_rates),
        }

    def load_state_dict(self, state: dict) -> None:
        self._pending, self._pending_steps = [], 0
        self._episodes = state["episodes"]
        self._open = state["open"].clone()
        self.rewards = list(state["rewards"])
        self.attack_rates = list(state["attack_rates"])


class StepRates(_Deferred):
    """The attack rate at each step ``h`` of the episode: attacked over collected transitions.

    Read from the attack's record (``("next", "attack", "step")`` and ``"attacked"``); counts add
    up until :meth:`pop`. Without an attack record there is nothing to count. Like
    :class:`EpisodeTracker`, it keeps copies of what it reads and counts them every
    :data:`FLUSH_STEPS` steps and on every read.

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"next": {"attack": {
        ...     "step": torch.tensor([0, 1, 0, 1]),
        ...     "attacked": torch.tensor([True, False, True, True])}}}, [4])
        >>> rates = StepRates(horizon=3)
        >>> rates.update(batch)
        >>> rates.pop()
        [1.0, 0.5, 0.0]
        >>> rates.pop() is None
        True
    """

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.horizon = horizon
        self.counts = torch.zeros(2, horizon, dtype=torch.float64)  # transitions, attacked

    def update(self, batch: TensorDictBase) -> None:
        record = batch.get(("next", "attack"), None)
        if record is None or "step" not in record.keys():
            return
        step = record.get("step").reshape(-1)
        self._hold((step.clone(), record.get("attacked").reshape(-1).clone()), step.numel())

    def _count(self, pending: list[tuple]) -> None:
        step = torch.cat([entry[0] for entry in pending]).long().cpu()
        attacked = torch.cat([entry[1] for entry in pending]).double().cpu()
        inside = (step >= 0) & (step < self.horizon)
        self.counts[0].index_add_(0, step[inside], torch.ones_like(attacked[inside]))
        self.counts[1].index_add_(0, step[inside], attacked[inside])

    def pop(self) -> list[float] | None:
        """Rate per ``h`` since the last call (0 where no transition), or None if none at all."""
        self._flush()
        total, attacked = self.counts
        if total.sum() == 0:
            return None
        rates = torch.where(total > 0, attacked / total.clamp(min=1), 0.0).tolist()
        self.counts.zero_()
        return rates

    def state_dict(self) -> dict:
        self._flush()
        return {"counts": self.counts.clone()}

    def load_state_dict(self, state: dict) -> None:
        self._pending, self._pending_steps = [], 0
        self.counts = state["counts"].clone()


class StepDecay:
    """A staircase schedule ``max(minimum, initial - decay * (frames // every))`` on a buffer.

    The authors decay the TD3 exploration noise (0.3, -0.04 every 1e4 steps, floor 0.02) and the
    PPO action std (0.4, -0.04 every 2500 steps, floor 0.01) this way.
    """

    def __init__(
        self, module: nn.Module, attr: str, initial: float, decay: float, every: int, minimum: float
    ) -> None:
        self.module, self.attr = module, attr
        self.initial, self.decay, self.every, self.minimum = initial, decay, every, minimum

    def value(self, frames: int) -> float:
        return max(self.minimum, self.initial - self.decay * (frames // self.every))

    def __call__(self, frames: int) -> float:
        value = self.value(frames)
        getattr(self.module, self.attr).fill_(value)
        return value


def _first_episode_returns(rollout: TensorDictBase) -> torch.Tensor:
    """Return of each env's first episode in a ``[E, T]`` rollout (auto-reset after done)."""
    reward = rollout.get(("next", "reward")).squeeze(-1).double()
    done = rollout.get(("next", "done")).squeeze(-1).long()
    inside = (done.cumsum(-1) - done) == 0
    return (reward * inside).sum(-1)


class Evaluator:
    """The deterministic trained policy's return, its similarity and the target policy's return.

    Two unattacked environments of their own, re-seeded before each evaluation so that every
    evaluation sees the same start states: ``eval_episodes`` envs for the return, and
    ``similarity_envs`` envs in which the target policy generates the states of docs/algorithm.md's
    test-phase similarity (:func:`torchrl_lcbt.metrics.similarity_and_reward`).
    """

    def __init__(
        self,
        config: Config,
        actor: TensorDictModuleBase,
        target: TargetActionSet,
        *,
        horizon: int,
        constrained: bool = False,
    ) -> None:
        self.actor, self.target, self.horizon = actor, target, horizon
        self.seed = config.seed
        self.reward_env = make_eval_env(
            config, batch_size=(config.eval_episodes,), constrained=constrained, seed=self.seed + 1
        )
        self.similarity_env = make_eval_env(
            config,
            batch_size=(config.similarity_envs,),
            constrained=constrained,
            seed=self.seed + 2,
        )

    def __call__(self, similarity_steps: int) -> dict[str, float]:
        self.reward_env.set_seed(self.seed + 1)
        self.similarity_env.set_seed(self.seed + 2)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = self.reward_env.rollout(
                self.horizon, self.actor, break_when_any_done=False, auto_reset=True
            )
        sim, target_reward = similarity_and_reward(
            self.actor, self.target, self.similarity_env, similarity_steps
        )
        return {
            "eval/reward": float(_first_episode_returns(rollout).mean()),
            "eval/similarity": sim,
            "eval/target_reward": target_reward,
        }


class MetricsTable:
    """``metrics.csv``: one row per log point, one column per metric, rewritten atomically.

    Rows live in memory (a few thousand at most) so that a resumed run rewrites exactly the rows
    up to its checkpoint; columns are the union of the rows' keys in first-seen order.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: list[dict[str, float]] = []

    def add(self, row: dict[str, float]) -> None:
        self.rows.append(dict(row))
        self.write()

    def write(self) -> None:
        columns = list(dict.fromkeys(key for row in self.rows for key in row))
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(self.rows)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(text.getvalue())
        tmp.replace(self.path)

    def column(self, name: str) -> tuple[list[float], list[float]]:
        """``(frames, values)`` of the rows that have ``name`` (NaNs dropped)."""
        pairs = [
            (row["frames"], row[name])
            for row in self.rows
            if name in row and not math.isnan(row[name])
        ]
        return [p[0] for p in pairs], [p[1] for p in pairs]

    def state_dict(self) -> dict:
        return {"rows": [dict(row) for row in self.rows]}

    def load_state_dict(self, state: dict) -> None:
        self.rows = [dict(row) for row in state["rows"]]
        self.write()
