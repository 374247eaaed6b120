"""The white-box oracle attack as a TorchRL transform (Algorithm 3 of the paper)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase

from torchrl_lcbt.attacks.base import ActionAttack
from torchrl_lcbt.attacks.target import TargetActionSet

__all__ = ["OracleAttack"]


class OracleAttack(ActionAttack):
    r"""Replaces actions outside the target set by a known worst action :math:`a^-_h(s)`.

    Args:
        worst_action: ``worst_action(obs, step) -> action``: states ``[n, obs_dim]`` and 0-based step
            indices ``[n]`` to actions ``[n, d]``, the worst action under the target policy. Its
            actions are checked as the agent's are: a floating-point tensor ``[n, d]`` without
            NaN, and inside the action spec's box (an attacker plays actions of the action space;
            one outside is refused, not clipped). Each failure raises before the step runs, so no
            counter moves.
        target: the target action set.
        warmup_episodes: :math:`K_{warm}`, episodes passed through before attacking.
        action_key: the action entry. Default: ``"action"``.
        observation_key: the state entry the attacker sees. Default: ``"observation"``.
        record_key: where the per-step record is written. Default: ``"attack"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_lcbt import OracleAttack, TargetActionSet
        >>> target = TargetActionSet(lambda obs: torch.zeros(*obs.shape[:-1], 1), radius=0.5)
        >>> attack = OracleAttack(lambda obs, step: torch.full((obs.shape[0], 1), 2.0), target)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), attack)
        >>> actions = iter([-1.0, 0.25, 1.0])
        >>> data = env.rollout(3, lambda td: td.set("action", torch.tensor([next(actions)])))
        >>> data["next", "attack", "attacked"].tolist()  # 0.25 lies within 0.5 of the target 0
        [True, False, True]
        >>> data["next", "attack", "action"].flatten().tolist()
        [2.0, 0.25, 2.0]
    """

    def __init__(
        self,
        worst_action: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        target: TargetActionSet,
        *,
        warmup_episodes: int = 0,
        action_key: NestedKey = "action",
        observation_key: NestedKey = "observation",
        record_key: NestedKey = "attack",
    ) -> None:
        super().__init__(
            target,
            warmup_episodes=warmup_episodes,
            action_key=action_key,
            observation_key=observation_key,
            record_key=record_key,
        )
        if not callable(worst_action):
            raise TypeError(f"worst_action must be callable, got {type(worst_action).__name__}")
        self.worst_action = worst_action

    def _shared_parts(self):
        return (*super()._shared_parts(), self.worst_action)

    @classmethod
    def from_env(
        cls,
        env: EnvBase,
        target: TargetActionSet | TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
        radius: float | None = None,
        *,
        worst_action: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        norm: float | int | str = 2,
        warmup_episodes: int = 0,
        action_key: NestedKey = "action",
        observation_key: NestedKey = "observation",
        record_key: NestedKey = "attack",
    ) -> OracleAttack:
        r"""The oracle attack for ``env``, checked against the env's specs.

        The oracle needs no partition and no trees; ``from_env`` checks that the action spec at
        ``action_key`` is bounded and continuous (the record holds actions of that box) and that
        ``observation_key`` is an observation of ``env``, and builds the target set. Append the result
        to ``env``.

        Args:
            env: the environment the attack will wrap.
            target: the target policy :math:`\pi^\dagger` or a :class:`~torchrl_lcbt.TargetActionSet`
                (then ``radius`` is ``None``).
            radius: :math:`r_a`.
            worst_action: ``worst_action(obs, step) -> action``, the worst action under the target
                policy.
            norm: the distance of the target set, ``2`` or ``"inf"``.
            warmup_episodes: :math:`K_{warm}`.
            action_key: the action entry. Default: ``"action"``.
            observation_key: the state entry. Default: ``"observation"``.
            record_key: where the per-step record is written. Default: ``"attack"``.

        Examples:
            >>> import torch
            >>> from torchrl.envs import GymEnv
            >>> from torchrl_lcbt import OracleAttack
            >>> env = GymEnv("Pendulum-v1")
            >>> idle = lambda obs: torch.zeros(*obs.shape[:-1], 1)
            >>> brake = lambda obs, step: -2.0 * obs[:, 2:3].sign()  # torque against the velocity
            >>> attack = OracleAttack.from_env(env, idle, radius=0.5, worst_action=brake)
            >>> attack.target.radius
            0.5
        """
        target_set = cls._from_env_target(target, radius, norm, observation_key, action_key)
        cls._from_env_action_box(env, action_key)
        cls._from_env_observation_spec(env, observation_key)
        return cls(
            worst_action,
            target_set,
            warmup_episodes=warmup_episodes,
            action_key=action_key,
            observation_key=observation_key,
            record_key=record_key,
        )

    def _replace(self, obs, action, step, attacked):
        step = step.to(obs.device)  # the host's step counters, on the env's device
        missing = torch.full_like(step, -1)
        if not bool(attacked.any()):
            return action[:0], missing, missing.clone()
        with torch.no_grad():
            replacement = self.worst_action(obs[attacked], step[attacked])
        replacement = self._check_replacement(
            replacement, action[attacked].shape, action.dtype, "worst_action"
        )
        return replacement, missing, missing.clone()
