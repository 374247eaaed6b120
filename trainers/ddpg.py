"""DDPG (Lillicrap et al., 2016): one loop over a TorchRL ``Collector`` with ``DDPGLoss``.

Defaults are the authors' DDPG on Env 1: 400-300 networks, actor lr 1e-4, critic lr 1e-3,
batch 64, tau 0.001, gamma 0.99, 10000 warm-up steps, Ornstein-Uhlenbeck noise (theta 0.15,
sigma 0.5). Run it with ``lcbt-train --algo ddpg``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.modules import OrnsteinUhlenbeckProcessModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl_lcbt.trainers.builders import (
    Agent,
    LerpSoftUpdate,
    LossCalls,
    adam,
    clip_gradients,
    make_actor,
    make_collector,
    make_off_policy_buffer,
    make_qvalue,
    make_train_env,
    policy_mlp,
    policy_sync,
    replay_batch,
    updates_per_batch,
)
from torchrl_lcbt.trainers.config import Config
from torchrl_lcbt.trainers.monitor import RunMonitor

if TYPE_CHECKING:
    from torchrl_lcbt.trainers.run import Run

__all__ = ["LOSS_CALLS", "make_agent", "make_optimizer", "train", "update"]

LOSS_CALLS = ("forward",)
"""The loss module's calls an update makes (:class:`~torchrl_lcbt.trainers.builders.LossCalls`)."""


def make_agent(config: Config, env: EnvBase) -> Agent:
    """Actor, critic, their target copies (inside the loss) and the OU exploration policy."""
    actor = make_actor(config, env)
    critic = make_qvalue(config, env)
    # The authors' DDPG keeps target copies of both networks (delay_actor defaults to False here).
    loss = DDPGLoss(actor, critic, loss_function="l2", delay_actor=True, delay_value=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    # eps_init == eps_end: the authors keep sigma fixed (``eps`` scales the noise; with
    # --ou-scale-decay the run's schedule sets it from the step count); the noise restarts at
    # each episode start (the env's InitTracker marks them).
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
        # Flat (actor's modules, then the noise): a multi-process collector's weight sync maps
        # the actor's weights onto the workers' policy by key, which must start with the actor's.
        policy=TensorDictSequential(*actor.module, noise),
        loss=loss,
        network=policy_mlp(actor),
        exploration=(noise, "eps"),
        activation="relu",
    )


def make_optimizer(config: Config, loss: DDPGLoss):
    """One Adam with an actor group and a critic group, each with its own learning rate.

    One optimiser suffices: ``DDPGLoss`` detaches the critic in the actor loss and the actor in
    the value loss, so the summed loss gives each group only its own gradient.
    """
    return adam(
        [
            (loss, "actor_network_params", config.actor_lr),
            (loss, "value_network_params", config.critic_lr),
        ]
    )


def update(
    config: Config, loss: DDPGLoss | LossCalls, optimizer, target_updater: SoftUpdate, sample
):
    """One gradient update on a replay sample, then the soft update of the target networks
    (``loss``: the loss module or its :class:`LossCalls`, eager or compiled)."""
    losses = loss(sample)
    optimizer.zero_grad()
    (losses["loss_actor"] + losses["loss_value"]).backward()
    clip_gradients(optimizer, config.max_grad_norm)
    optimizer.step()
    target_updater.step()
    return losses.detach()


def train(run: Run) -> dict[str, Any]:
    """Trains DDPG on the run's (possibly attacked) env; returns the run's summary."""
    config = run.config
    env = make_train_env(config, run.attack, constrained=config.train_target)
    agent = make_agent(config, env)
    loss = agent.loss
    collector = make_collector(config, env, agent.policy)
    sync_policy = policy_sync(collector, agent.policy)
    replay_buffer = make_off_policy_buffer(config)
    optimizer = make_optimizer(config, loss)
    target_updater = LerpSoftUpdate(loss, tau=config.tau)
    monitor = RunMonitor(
        run, collector, agent, loss=loss, optimizer=optimizer, replay_buffer=replay_buffer
    )
    num_updates = updates_per_batch(config)
    calls = LossCalls(loss, LOSS_CALLS, compiled=config.compile)  # --compile

    for batch in monitor.collect(collector):
        # the warm-up's random steps are kept, as the authors' DDPG does
        replay_buffer.extend(replay_batch(batch, loss))
        losses = None
        if monitor.learning:
            for _ in range(num_updates):
                losses = update(config, calls, optimizer, target_updater, replay_buffer.sample())
            sync_policy()
        monitor.end_batch(losses, num_updates if losses is not None else 0)
    return monitor.finish()
