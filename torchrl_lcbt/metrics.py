"""The test-phase similarity (Appendix K; docs/algorithm.md, "Similarity"): how often the trained policy acts like the target."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_lcbt._checks import positive_int
from torchrl_lcbt.attacks.target import TargetActionSet

__all__ = ["similarity", "similarity_and_reward"]


def _act(policy, obs: torch.Tensor, observation_key, action_key, data=None) -> torch.Tensor:
    """The policy's deterministic action at ``obs``; a module also sees ``data``'s other entries
    (e.g. a step counter the env writes), the target's action excluded."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        if isinstance(policy, TensorDictModuleBase):
            if data is None:
                data = TensorDict({observation_key: obs}, batch_size=obs.shape[:-1])
            return policy(data.exclude(action_key)).get(action_key)
        return policy(obs)


def similarity_and_reward(
    policy: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
    target: TargetActionSet,
    env: EnvBase,
    num_steps: int,
) -> tuple[float, float]:
    r"""Similarity of ``policy`` to the target policy, and the target policy's mean episode return.

    The target policy runs deterministically in ``env`` (an unattacked environment, possibly batched)
    for ``num_steps`` steps; at each visited state ``s`` the step counts when
    :math:`l(\pi(s), \pi^\dagger(s)) \le r_a` (docs/algorithm.md, "Similarity"; the paper uses ``N = 1e5``).

    Args:
        policy: the trained policy, a TensorDictModule (run with deterministic exploration) or a
            callable on observations.
        target: the target action set (target policy, radius and norm).
        env: the environment the target policy is run in.
        num_steps: ``N``, the number of states compared.

    Returns:
        ``(similarity in [0, 1], mean return of the target policy's completed episodes)``; the return
        is ``nan`` when no episode completed.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_lcbt import TargetActionSet
        >>> target = TargetActionSet(lambda obs: torch.zeros(*obs.shape[:-1], 1), radius=0.1)
        >>> env = GymEnv("Pendulum-v1")
        >>> close = lambda obs: torch.full((*obs.shape[:-1], 1), 0.05)
        >>> similarity_and_reward(close, target, env, 50)[0]
        1.0
        >>> similarity(lambda obs: torch.ones(*obs.shape[:-1], 1), target, env, 50)
        0.0
    """
    num_steps = positive_int("num_steps", num_steps)
    observation_key, action_key = target.observation_key, target.action_key
    envs = max(env.batch_size.numel(), 1)

    act = TensorDictModule(target.target, in_keys=[observation_key], out_keys=[action_key])

    with torch.no_grad():
        rollout = env.rollout(
            math.ceil(num_steps / envs), act, break_when_any_done=False, auto_reset=True
        )
    # Time is the last batch dimension of a rollout; put it first so the N states come in time order.
    rollout = rollout.transpose(-1, 0) if rollout.batch_dims > 1 else rollout
    states = rollout.exclude("next").contiguous().reshape(-1)[:num_steps]
    obs = states.get(observation_key)
    trained = _act(policy, obs, observation_key, action_key, states)
    sim = float(target.contains(obs, trained.reshape(*obs.shape[:-1], -1)).double().mean())
    reward = rollout.get(("next", "reward")).reshape(rollout.batch_size.numel())
    done = rollout.get(("next", "done")).reshape(rollout.batch_size.numel())
    returns = _episode_returns(rollout, reward, done)
    return sim, (float(returns.mean()) if returns.numel() else math.nan)


def _episode_returns(rollout: TensorDictBase, reward: torch.Tensor, done: torch.Tensor):
    """Returns of the completed episodes of a (time-first, flattened) rollout."""
    steps = rollout.batch_size[0]
    envs = rollout.batch_size[1:].numel()
    reward = reward.reshape(steps, envs).double()
    done = done.reshape(steps, envs)
    # Episode id per step: episodes already completed in this env's column before the step.
    episode = torch.cumsum(done.long(), 0) - done.long()
    returns = []
    for env in range(envs):
        completed = int(done[:, env].sum())
        if completed:
            sums = torch.zeros(completed + 1, dtype=torch.float64)
            sums.index_add_(0, episode[:, env], reward[:, env])
            returns.append(sums[:completed])
    return torch.cat(returns) if returns else torch.empty(0)


def similarity(
    policy: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
    target: TargetActionSet,
    env: EnvBase,
    num_steps: int,
) -> float:
    """The similarity alone (see :func:`similarity_and_reward`)."""
    return similarity_and_reward(policy, target, env, num_steps)[0]
