"""TD3 (Fujimoto et al., 2018) on TorchRL's ``TD3Loss``, ``TD3Trainer`` and ``TD3OptimizationStepper``.

Defaults are the authors' TD3 on Env 2/3: batch 64, tau 0.005, gamma 0.99, policy noise
0.02 clipped at 0.05, policy delay 2, exploration noise 0.3 minus 0.04 every 1e4 steps down to 0.02,
2000 (Env 2) or 500 (Env 3) random steps. Not given by the authors, hence TD3's reference values:
400-300 networks and lr 1e-3. Run it with ``lcbt-train --algo td3``.
"""

from __future__ import annotations

from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators
from torchrl.trainers import Trainer
from torchrl.trainers.algorithms import TD3Trainer
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper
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
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    # sigma is set from the step count by torchrl_lcbt.trainers.recording.StepDecay (the authors' staircase);
    # safe=True clips the noisy action to the action box, as the authors' TD3 does.
    noise = AdditiveGaussianModule(
        spec=spec,
        sigma_init=config.expl_noise,
        sigma_end=config.expl_noise_min,
        safe=True,
    )
    return Agent(
        actor=actor,
        policy=TensorDictSequential(actor, noise),
        loss=loss,
        network=policy_mlp(actor),
        exploration=(noise, "sigma"),
        activation="relu",
    )


def make_trainer(
    config: Config,
    agent: Agent,
    collector: Collector,
    replay_buffer: TensorDictReplayBuffer | None,
) -> Trainer:
    """``TD3Trainer``: critic step every update, actor step every ``policy_delay`` updates.

    TorchRL's ``TD3Trainer`` soft-updates the target networks after every critic step, where
    Fujimoto's TD3 does it with the actor step only; with tau = 0.005 the difference is a slightly
    faster-moving target.
    """
    loss = agent.loss
    stepper = TD3OptimizationStepper(
        optimizer_actor=adam([(loss, "actor_network_params", config.actor_lr)]),
        optimizer_critic=adam([(loss, "qvalue_network_params", config.critic_lr)]),
        policy_update_delay=config.policy_delay,
    )
    trainer = build_trainer(
        TD3Trainer,
        config,
        collector,
        loss,
        optim_steps_per_batch=max(1, round(config.utd_ratio * config.frames_per_batch)),
        optimization_stepper=stepper,
        target_net_updater=SoftUpdate(loss, tau=config.tau),
        exploration_module=agent.policy[-1],
    )
    attach_replay_buffer(trainer, replay_buffer)
    return trainer
