"""TD3 (Fujimoto et al., 2018): one loop over a TorchRL ``Collector`` with ``TD3Loss``.

Defaults are the authors' TD3 on Env 2/3: batch 64, tau 0.005, gamma 0.99, policy noise
0.02 clipped at 0.05, policy delay 2, exploration noise 0.3 minus 0.04 every 1e4 steps down to 0.02,
2000 (Env 2) or 500 (Env 3) random steps. Not given by the authors, hence TD3's reference values:
400-300 networks and lr 1e-3. As in Fujimoto's TD3, the target networks move with the delayed actor
update. Run it with ``lcbt-train --algo td3``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators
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

__all__ = ["LOSS_CALLS", "Optimizers", "make_agent", "make_optimizer", "train", "update"]

LOSS_CALLS = ("value_loss", "actor_loss")
"""The loss module's calls an update makes (:class:`~torchrl_lcbt.trainers.builders.LossCalls`)."""


def make_agent(config: Config, env: EnvBase) -> Agent:
    """Actor, twin critics (inside the loss) and the Gaussian exploration policy."""
    actor = make_actor(config, env)
    critic = make_qvalue(config, env)
    spec = env.full_action_spec["action"]
    loss = TD3Loss(
        actor,
        critic,
        # unbatched: the loss draws its smoothing noise for replay samples, not for the envs
        action_spec=env.full_action_spec_unbatched["action"],
        num_qvalue_nets=2,
        policy_noise=config.policy_noise,
        noise_clip=config.noise_clip,
        loss_function="l2",
        # On the CPU a loop over the two critics is faster than torch.vmap over them, eager
        # (1.75x a plain-PyTorch update with vmap, 1.65x without) and compiled (vmap's batched
        # matrix products: 1.56x against 1.20x); the pairs of benchmarks/train_step.py. Compiled,
        # the loop needs LossCalls' guard filter and its TensorDict-out-of-pytree wrapper
        # (builders.keep_guard, builders._outside_pytree).
        deactivate_vmap=torch.device(config.device).type == "cpu",
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    # sigma is set from the step count by the run's schedule (the authors' staircase). The
    # module clips the noisy action to the action box (its spec's projection), as the authors'
    # TD3 does; safe=True would project it a second time in a forward hook (0.14-0.22 ms a step
    # at --preset paper) and the actor's own output is inside the box already.
    noise = AdditiveGaussianModule(
        spec=spec,
        sigma_init=config.expl_noise,
        sigma_end=config.expl_noise_min,
        safe=False,
    )
    return Agent(
        actor=actor,
        policy=TensorDictSequential(actor, noise),
        loss=loss,
        network=policy_mlp(actor),
        exploration=(noise, "sigma"),
        activation="relu",
    )


class Optimizers:
    """The actor's and the critics' Adam and the count of critic updates (for the delay),
    checkpointed together."""

    def __init__(self, actor: torch.optim.Optimizer, critic: torch.optim.Optimizer) -> None:
        self.actor, self.critic = actor, critic
        self.critic_updates = 0

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_updates": self.critic_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.critic_updates = state["critic_updates"]
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])


def make_optimizer(config: Config, loss: TD3Loss) -> Optimizers:
    """Separate optimisers: the critics step at every update, the actor every ``policy_delay``."""
    return Optimizers(
        adam([(loss, "actor_network_params", config.actor_lr)]),
        adam([(loss, "qvalue_network_params", config.critic_lr)]),
    )


def update(
    config: Config,
    loss: TD3Loss | LossCalls,
    optimizers: Optimizers,
    target_updater: SoftUpdate,
    sample,
) -> TensorDict:
    """One update of the critics on a replay sample; every ``policy_delay``-th one also updates
    the actor and soft-updates the target networks."""
    loss_qvalue, _ = loss.value_loss(sample)
    optimizers.critic.zero_grad()
    loss_qvalue.backward()
    clip_gradients(optimizers.critic, config.max_grad_norm)
    optimizers.critic.step()
    optimizers.critic_updates += 1
    losses = {"loss_qvalue": loss_qvalue.detach()}
    if optimizers.critic_updates % config.policy_delay == 0:
        loss_actor, _ = loss.actor_loss(sample)
        optimizers.actor.zero_grad()
        loss_actor.backward()
        clip_gradients(optimizers.actor, config.max_grad_norm)
        optimizers.actor.step()
        target_updater.step()
        losses["loss_actor"] = loss_actor.detach()
    return TensorDict(losses)


def train(run: Run) -> dict[str, Any]:
    """Trains TD3 on the run's (possibly attacked) env; returns the run's summary."""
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
