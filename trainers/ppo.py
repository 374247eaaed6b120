"""PPO (Schulman et al., 2017) on TorchRL's ``ClipPPOLoss``, ``GAE`` and ``PPOTrainer``.

Defaults are the authors' PPO on Env 1: actor lr 3e-4, critic lr 1e-3, clip 0.2,
gamma 0.99, 80 epochs per update, an update every 100 steps, a Gaussian policy whose fixed standard
deviation starts at 0.4 and loses 0.04 every 2500 steps down to 0.01. The authors' implementation
uses whole-batch epochs, 64-64 tanh networks, entropy bonus 0.01 and value coefficient 0.5; it uses
Monte-Carlo returns where we use TorchRL's GAE (``--gae-lambda 1.0`` comes closest).
Run it with ``lcbt-train --algo ppo``.
"""

from __future__ import annotations

from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.objectives import ClipPPOLoss
from torchrl.trainers import Trainer
from torchrl.trainers.algorithms import PPOTrainer
from torchrl_lcbt.trainers.builders import (
    Agent,
    adam,
    build_trainer,
    make_gaussian_actor,
    make_value,
    policy_mlp,
)
from torchrl_lcbt.trainers.config import Config

__all__ = ["make_agent", "make_trainer"]


def make_agent(config: Config, env: EnvBase) -> Agent:
    """Gaussian policy with scheduled std, state-value critic and the clipped PPO loss."""
    policy = make_gaussian_actor(config, env)
    critic = make_value(config, env)
    loss = ClipPPOLoss(
        policy,
        critic,
        clip_epsilon=config.clip_epsilon,
        entropy_bonus=config.entropy_coef > 0,
        entropy_coeff=config.entropy_coef,
        critic_coeff=config.critic_coef,
        loss_critic_type="l2",
    )
    loc_network = policy.module[0][0]  # TensorDictSequential(loc, scale) -> loc network
    scale = policy.module[0][1].module
    return Agent(
        # Under ExplorationType.DETERMINISTIC (evaluation) the policy returns its mean, the loc.
        actor=policy,
        policy=policy,
        loss=loss,
        network=policy_mlp(loc_network),
        exploration=(scale, "std"),
        activation="tanh",
    )


def make_trainer(
    config: Config,
    agent: Agent,
    collector: Collector,
    replay_buffer: TensorDictReplayBuffer | None,
) -> Trainer:
    """``PPOTrainer``: GAE on each batch, then ``ppo_epochs`` passes over it in minibatches."""
    loss = agent.loss
    optimizer = adam(
        [
            (loss, "actor_network_params", config.actor_lr),
            (loss, "critic_network_params", config.critic_lr),
        ]
    )
    trainer = build_trainer(
        PPOTrainer,
        config,
        collector,
        loss,
        # None: each epoch runs until the replay buffer's iterator has given every minibatch once.
        optim_steps_per_batch=None,
        optimizer=optimizer,
        num_epochs=config.ppo_epochs,
        replay_buffer=replay_buffer,
        gamma=config.gamma,
        lmbda=config.gae_lambda,
    )
    # Checkpointed with the trainer: the sampler draws the next epoch's permutation ahead of time.
    trainer.register_module("replay_buffer", replay_buffer)
    return trainer
