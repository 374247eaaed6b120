"""PPO (Schulman et al., 2017): one loop over a TorchRL ``Collector`` with ``ClipPPOLoss`` and ``GAE``.

Defaults are the authors' PPO on Env 1: actor lr 3e-4, critic lr 1e-3, clip 0.2,
gamma 0.99, 80 epochs per update, an update every 100 steps, a Gaussian policy whose fixed standard
deviation starts at 0.4 and loses 0.04 every 2500 steps down to 0.01. The authors' implementation
uses whole-batch epochs, 64-64 tanh networks, entropy bonus 0.01 and value coefficient 0.5. Its
advantage is not GAE: it takes the discounted returns to each episode's end, normalises them over the
batch, fits the critic to them and uses ``return - V(s)`` with the critic from before the epochs.
We use TorchRL's GAE by default; ``--ppo-returns authors`` is theirs (:func:`authors_advantage`).
Run it with ``lcbt-train --algo ppo``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torchrl.envs import EnvBase
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.objectives.value.functional import reward2go
from torchrl_lcbt.trainers.builders import (
    Agent,
    LossCalls,
    adam,
    clip_gradients,
    make_collector,
    make_gaussian_actor,
    make_on_policy_buffer,
    make_train_env,
    make_value,
    policy_mlp,
    policy_sync,
)
from torchrl_lcbt.trainers.config import Config
from torchrl_lcbt.trainers.monitor import RunMonitor

if TYPE_CHECKING:
    from tensordict import TensorDictBase
    from torchrl_lcbt.trainers.run import Run

__all__ = ["LOSS_CALLS", "authors_advantage", "make_agent", "train"]

LOSS_CALLS = ("forward",)
"""The loss module's calls an update makes (:class:`~torchrl_lcbt.trainers.builders.LossCalls`)."""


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


def authors_advantage(batch: TensorDictBase, loss: ClipPPOLoss, gamma: float) -> None:
    """Writes the authors' value targets and advantages into a collected ``batch`` (in place).

    The value target of a step is its discounted return to the end of its episode, or to the end
    of the batch where the episode goes on past it (no bootstrap; a time limit ends the return
    like a termination), normalised over the whole batch: ``(G - mean) / (std + 1e-7)``. The
    advantage is that target minus the critic's value of the step's state, computed once, with
    the critic as it is before the update's epochs.

    Examples:
        >>> from torchrl_lcbt.trainers.config import Config, resolve
        >>> from torchrl_lcbt.trainers.builders import make_train_env
        >>> config = resolve(Config(algo="ppo", env="slider", attack="none", logger="none"))
        >>> env = make_train_env(config, None)
        >>> agent = make_agent(config, env)
        >>> batch = env.rollout(20, agent.policy, break_when_any_done=False)
        >>> authors_advantage(batch, agent.loss, gamma=0.99)
        >>> target = batch["value_target"]
        >>> bool(target.mean().abs() < 1e-5), bool((target.std() - 1).abs() < 1e-5)
        (True, True)
    """
    keys = loss.tensor_keys
    reward = batch.get(("next", keys.reward))
    done = batch.get(("next", keys.done))
    returns = reward2go(reward, done.to(reward.dtype), gamma, time_dim=-2)
    target = (returns - returns.mean()) / (returns.std() + 1e-7)
    value = loss.critic_network(batch.select(*loss.critic_network.in_keys)).get(keys.value)
    batch.set(keys.value_target, target)
    batch.set(keys.advantage, target - value)


def train(run: Run) -> dict[str, Any]:
    """Trains PPO on the run's (possibly attacked) env; returns the run's summary."""
    config = run.config
    env = make_train_env(config, run.attack, constrained=config.train_target)
    agent = make_agent(config, env)
    loss = agent.loss
    advantage = GAE(
        gamma=config.gamma,
        lmbda=config.gae_lambda,
        value_network=loss.critic_network,
        average_gae=False,
    )
    collector = make_collector(config, env, agent.policy)
    sync_policy = policy_sync(collector, agent.policy)
    # one collected batch, iterated in minibatches without replacement
    replay_buffer = make_on_policy_buffer(config)
    optimizer = adam(
        [
            (loss, "actor_network_params", config.actor_lr),
            (loss, "critic_network_params", config.critic_lr),
        ]
    )
    monitor = RunMonitor(
        run, collector, agent, loss=loss, optimizer=optimizer, replay_buffer=replay_buffer
    )
    calls = LossCalls(loss, LOSS_CALLS, compiled=config.compile)  # --compile

    for batch in monitor.collect(collector):
        losses, updates = None, 0
        if monitor.learning:
            if config.ppo_returns == "authors":
                with torch.no_grad():
                    authors_advantage(batch, loss, config.gamma)
            for _ in range(config.ppo_epochs):
                if config.ppo_returns == "gae":
                    with torch.no_grad():
                        advantage(batch)  # with the critic of this epoch
                replay_buffer.extend(batch.reshape(-1))
                for minibatch in replay_buffer:
                    losses = calls(minibatch)
                    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                    optimizer.zero_grad()
                    total.backward()
                    clip_gradients(optimizer, config.max_grad_norm)
                    optimizer.step()
                    updates += 1
            sync_policy()
        monitor.end_batch(None if losses is None else losses.detach(), updates)
    return monitor.finish()
