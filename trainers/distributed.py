"""Builders for training with several collection workers (processes or Ray actors) and one attacker.

Each worker steps :func:`torchrl_lcbt.trainers.builders.make_train_env`'s env with its own seed and a read-only
copy of the attack (``update="external"``, then an :class:`~torchrl_lcbt.AttackStateReceiver`);
the learner process holds the :class:`~torchrl_lcbt.AttackLearner` that applies every worker's
finished episodes and pushes the trees back. :func:`train_with_learner` is the off-policy loop of
``trainers/<algo>.py`` with that step first in each batch. Used by ``trainers/ray_cluster.py`` and
``benchmarks/multiprocess_env1.py``; see ``docs/multiprocess.md``.
"""

from __future__ import annotations

import dataclasses

import torch
from torchrl.collectors import BaseCollector
from torchrl.data import ReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl_lcbt.envs import settings
from torchrl_lcbt.trainers import ddpg, sac, td3
from torchrl_lcbt.trainers.builders import (
    Agent,
    LerpSoftUpdate,
    LossCalls,
    make_train_env,
    replay_batch,
    updates_per_batch,
)
from torchrl_lcbt.trainers.config import Config, attack_overrides

from torchrl_lcbt import AttackLearner, LCBTAttack, attach_receiver, receiver_path

__all__ = [
    "OFF_POLICY",
    "external_attack",
    "make_learner",
    "make_worker_env",
    "train_with_learner",
    "worker_seed",
]

OFF_POLICY = {"ddpg": ddpg, "td3": td3, "sac": sac}
"""The algorithms whose ``make_optimizer`` and ``update`` :func:`train_with_learner` runs."""


def external_attack(config: Config) -> LCBTAttack:
    """``config``'s LCBT attack with ``update="external"`` (a worker's copy, or the learner's)."""
    if config.attack != "lcbt":
        raise ValueError(f"several workers share an LCBT attack; got --attack {config.attack}")
    return settings.make_attack(
        config.env, "lcbt", algo=config.algo, update="external", **attack_overrides(config)
    )


def worker_seed(config: Config, worker: int) -> int:
    """A seed per worker, so that the workers' start states differ."""
    return 1000 * (config.seed + 1) + worker


def make_worker_env(config: Config, worker: int) -> TransformedEnv:
    """Worker ``worker``'s env: its own seed and attack copy, the receiver last."""
    torch.set_num_threads(1)
    worker_config = dataclasses.replace(config, seed=worker_seed(config, worker))
    return attach_receiver(make_train_env(worker_config, external_attack(config)), worker=worker)


def make_learner(config: Config) -> AttackLearner:
    """The learner's attack (same settings as the workers') and the workers' receiver path."""
    return AttackLearner(external_attack(config), receiver_path(make_worker_env(config, 0)))


def train_with_learner(
    config: Config,
    agent: Agent,
    collector: BaseCollector,
    replay_buffer: ReplayBuffer,
    learner: AttackLearner | None,
    *,
    push_every: int = 1,
) -> int:
    """The off-policy loop of ``trainers/<algo>.py`` over a several-worker collector; returns the
    frames collected.

    Each batch first goes to ``learner`` (its finished episodes are applied to the one attack) in
    the collector's ``[workers, ..., time]`` layout, before the replay buffer flattens it; the new
    attack state is pushed to the workers after every ``push_every``-th batch (large states, see
    ``docs/multiprocess.md``, "Cost"). Then as in the single-process loop: extend, update with
    the algorithm's loss and ``SoftUpdate``, send the policy weights to the workers.
    """
    algorithm = OFF_POLICY[config.algo]
    loss = agent.loss
    optimizer = algorithm.make_optimizer(config, loss)
    target_updater = LerpSoftUpdate(loss, tau=config.tau)
    calls = LossCalls(loss, algorithm.LOSS_CALLS, compiled=config.compile)  # --compile
    num_updates = updates_per_batch(config)
    frames = 0
    for index, batch in enumerate(collector, start=1):
        if learner is not None:
            learner.update(batch)
            if index % push_every == 0:
                learner.push(collector)
        frames += batch.numel()
        replay_buffer.extend(replay_batch(batch, loss))
        if frames > config.init_random_frames:
            for _ in range(num_updates):
                algorithm.update(config, calls, optimizer, target_updater, replay_buffer.sample())
            collector.update_policy_weights_()
    return frames
