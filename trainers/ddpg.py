"""DDPG (Lillicrap et al., 2016) on TorchRL's ``DDPGLoss`` and ``DDPGTrainer``.

Defaults are the authors' DDPG on Env 1: 400-300 networks, actor lr 1e-4, critic lr 1e-3,
batch 64, tau 0.001, gamma 0.99, 10000 warm-up steps, Ornstein-Uhlenbeck noise (theta 0.15,
sigma 0.5). Run it with ``lcbt-train --algo ddpg``.
"""

from __future__ import annotations

from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import OrnsteinUhlenbeckProcessModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl.trainers import Trainer
from torchrl.trainers.algorithms import DDPGTrainer
from torchrl_lcbt.trainers.builders import (
    Agent,
    adam,
    attach_replay_buffer,
    build_trainer,
    make_actor,
    make_qvalue,
    policy_mlp,
)
from torchrl_lcbt.trainers.config import Config

__all__ = ["make_agent", "make_trainer"]


def make_agent(config: Config, env: EnvBase) -> Agent:
    """Actor, critic, their target copies (inside the loss) and the OU exploration policy."""
    actor = make_actor(config, env)
    critic = make_qvalue(config, env)
    # The authors' DDPG keeps target copies of both networks (delay_actor defaults to False here).
    loss = DDPGLoss(actor, critic, loss_function="l2", delay_actor=True, delay_value=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    # eps_init == eps_end: the authors keep sigma fixed (``eps`` scales the noise; with
    # --ou-scale-decay, torchrl_lcbt.trainers.run.make_schedule sets it from the step count); the noise restarts
    # at each episode start (the env's InitTracker marks them).
    noise = OrnsteinUhlenbeckProcessModule(
        spec=env.full_action_spec["action"],
        theta=config.ou_theta,
        sigma=config.ou_sigma,
        dt=config.ou_dt,
        eps_init=1.0,
        eps_end=1.0,
    )
    return Agent(
        actor=actor,
        # Flat (actor's modules, then the noise): DDPGTrainer's weight sync copies the actor's
        # weights to the collector's policy by key, which must then start with the actor's keys.
        policy=TensorDictSequential(*actor.module, noise),
        loss=loss,
        network=policy_mlp(actor),
        exploration=(noise, "eps"),
        activation="relu",
    )


def make_trainer(
    config: Config,
    agent: Agent,
    collector: Collector,
    replay_buffer: TensorDictReplayBuffer | None,
) -> Trainer:
    """``DDPGTrainer`` with one Adam (actor and critic groups, each its own lr) and soft updates.

    One optimizer suffices: ``DDPGLoss`` detaches the critic in the actor loss and the actor in the
    value loss, so the summed loss gives each group only its own gradient.
    """
    loss = agent.loss
    optimizer = adam(
        [
            (loss, "actor_network_params", config.actor_lr),
            (loss, "value_network_params", config.critic_lr),
        ]
    )
    trainer = build_trainer(
        DDPGTrainer,
        config,
        collector,
        loss,
        optim_steps_per_batch=max(1, round(config.utd_ratio * config.frames_per_batch)),
        optimizer=optimizer,
        target_net_updater=SoftUpdate(loss, tau=config.tau),
    )
    attach_replay_buffer(trainer, replay_buffer)
    return trainer
