"""Builders for training with several collection workers (processes or Ray actors) and one attacker.

Each worker steps :func:`torchrl_lcbt.trainers.builders.make_train_env`'s env with its own seed and a read-only
copy of the attack (``update="external"``, then an :class:`~torchrl_lcbt.AttackStateReceiver`);
the learner process holds the :class:`~torchrl_lcbt.AttackLearner` that applies every worker's
finished episodes and pushes the trees back. :func:`install_learner` puts that step in front of a
TorchRL trainer's batch hooks. Used by ``trainers/ray_cluster.py`` and
``benchmarks/multiprocess_env1.py``; see ``docs/multiprocess.md``.
"""

from __future__ import annotations

import dataclasses

import torch
from torchrl.collectors import BaseCollector
from torchrl.envs import TransformedEnv
from torchrl.trainers import Trainer
from torchrl_lcbt.envs import settings
from torchrl_lcbt.trainers.builders import make_train_env
from torchrl_lcbt.trainers.config import Config, attack_overrides

from torchrl_lcbt import AttackLearner, LCBTAttack, attach_receiver, receiver_path

__all__ = ["external_attack", "install_learner", "make_learner", "make_worker_env", "worker_seed"]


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


def install_learner(
    trainer: Trainer, learner: AttackLearner, collector: BaseCollector, *, push_every: int = 1
) -> None:
    """Apply each batch's finished episodes and push the new state, before any other batch hook.

    First, because the replay-buffer hook returns the batch flattened to ``[frames]``, which would
    mix the workers' rows; the learner needs the collector's ``[workers, ..., time]`` layout.
    ``push_every``: push after every ``push_every``-th batch only (large states, see
    ``docs/multiprocess.md``, "Cost").
    """
    updates = [0]

    def apply_and_push(batch):
        learner.update(batch)
        updates[0] += 1
        if updates[0] % push_every == 0:
            learner.push(collector)
        return batch

    trainer.register_op("batch_process", apply_and_push)
    ops = trainer._batch_process_ops  # TorchRL appends; this hook must run first
    ops.insert(0, ops.pop())
