"""SAC (Haarnoja et al., 2018): one loop over a TorchRL ``Collector`` with ``SACLoss``.

The paper's tables have no SAC; the authors' code trains it on Env 3 (``attack_SAC`` in their
repository), and the defaults are that SAC's, which are also SAC's reference values (Haarnoja et
al.): 256-256 ReLU networks, batch 256, learning rates 3e-4 (actor, critics and temperature), tau
0.005, gamma 0.99, twin critics, a temperature alpha from 1 learned towards the entropy target
``-dim(action)``, one update per env step at ``--preset paper``, and 10,000 uniformly random steps
before the first update (``--init-random-frames``). The policy is stochastic: no exploration noise,
no schedule; evaluation and similarity take its deterministic action. Against an attack it waits
the authors' ``K_warm`` for it (50 episodes on vehicle5d, 0 elsewhere). Run it with ``lcbt-train
--algo sac``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torchrl.envs import EnvBase
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators
from torchrl_lcbt.trainers.builders import (
    Agent,
    LerpSoftUpdate,
    LossCalls,
    adam,
    clip_gradients,
    make_collector,
    make_off_policy_buffer,
    make_qvalue,
    make_sac_actor,
    make_train_env,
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
    """Tanh-Gaussian actor, twin critics with target copies and the temperature (in the loss)."""
    actor = make_sac_actor(config, env)
    critic = make_qvalue(config, env)
    loss = SACLoss(
        actor,
        critic,
        num_qvalue_nets=2,
        loss_function="l2",
        alpha_init=config.alpha_init,
        action_spec=env.full_action_spec_unbatched["action"],
        delay_qvalue=True,
        # On the CPU a loop over the two critics, as TD3's: compiled at the authors' batch 256 it
        # took 13.3-15.4 ms an update against 17.8-18.8 with torch.vmap (plain PyTorch
        # 12.5-15.2, eager either way 18.5-23.1; four interleaved blocks of 60 each, one process,
        # two training runs on the cores). LossCalls handles the loop's pytree registry.
        deactivate_vmap=torch.device(config.device).type == "cpu",
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    return Agent(
        actor=actor,
        policy=actor,
        loss=loss,
        network=actor.module[0][0].module,
        exploration=None,
        activation="relu",
    )


def make_optimizer(config: Config, loss: SACLoss):
    """One Adam over the actor, the critics and the log-temperature, each with its learning rate.

    One optimiser suffices: ``SACLoss`` detaches the critics in the actor loss, the actor in the
    critics' loss and the log-probabilities in the temperature loss.
    """
    return adam(
        [
            (loss, "actor_network_params", config.actor_lr),
            (loss, "qvalue_network_params", config.critic_lr),
            (loss, "log_alpha", config.alpha_lr),
        ]
    )


def update(
    config: Config, loss: SACLoss | LossCalls, optimizer, target_updater: SoftUpdate, sample
):
    """One gradient update on a replay sample, then the soft update of the target critics
    (``loss``: the loss module or its :class:`LossCalls`, eager or compiled)."""
    losses = loss(sample)
    optimizer.zero_grad()
    (losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]).backward()
    clip_gradients(optimizer, config.max_grad_norm)
    optimizer.step()
    target_updater.step()
    return losses.detach()


def train(run: Run) -> dict[str, Any]:
    """Trains SAC on the run's (possibly attacked) env; returns the run's summary."""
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
        replay_buffer.extend(replay_batch(batch, loss))
        losses = None
        if monitor.learning:
            for _ in range(num_updates):
                losses = update(config, calls, optimizer, target_updater, replay_buffer.sample())
            sync_policy()
        monitor.end_batch(losses, num_updates if losses is not None else 0)
    return monitor.finish()
