"""Naive baseline attacks: a uniform-random and a constant replacement, on the same base as LCBT's.

They answer the question the learned attack has to: is knowing which actions are bad worth
anything over replacing with an action that needs no knowledge at all? Both keep everything of
:class:`~torchrl_lcbt.ActionAttack`: the target set, warm-up, counters ``|tau|`` and ``|alpha|``, and
the ``"attack"`` record (``node`` and ``cell`` are ``-1``: there are no trees).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.data import Composite

from torchrl_lcbt.attacks.base import ActionAttack
from torchrl_lcbt.attacks.target import TargetActionSet

__all__ = ["ConstantAttack", "RandomAttack"]


def _box(attack: ActionAttack) -> tuple[torch.Tensor, torch.Tensor]:
    """The action box ``(low [d], high [d])`` of the attack's environment."""
    space = attack._action_spec().space
    dim = space.low.shape[-1]
    return space.low.reshape(-1, dim)[0], space.high.reshape(-1, dim)[0]


class RandomAttack(ActionAttack):
    r"""Replaces actions outside the target set by an action drawn uniformly from the action box.

    Each attacked step draws :math:`u \sim U[0, 1)^d` from the transform's own generator and executes
    ``low + u * (high - low)`` (the box of the environment's action spec). Draws are made for the
    attacked rows only, in row order, so a batch of environments draws what the same rows would
    draw one after another; the generator's state is part of ``state_dict()``.

    Args:
        target: the target action set.
        seed: seed of the transform's generator; ``None`` draws one from torch's global generator
            (so ``torch.manual_seed`` fixes it).
        warmup_episodes: :math:`K_{warm}`, episodes passed through before attacking.
        action_key: the action entry. Default: ``"action"``.
        observation_key: the state entry the attacker sees. Default: ``"observation"``.
        record_key: where the per-step record is written. Default: ``"attack"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_lcbt import RandomAttack, TargetActionSet
        >>> target = TargetActionSet(lambda obs: torch.zeros(*obs.shape[:-1], 1), radius=0.5)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), RandomAttack(target, seed=0))
        >>> actions = iter([-1.0, 0.25, 1.0])
        >>> data = env.rollout(3, lambda td: td.set("action", torch.tensor([next(actions)])))
        >>> data["next", "attack", "attacked"].tolist()  # 0.25 lies within 0.5 of the target 0
        [True, False, True]
        >>> [round(a, 4) for a in data["next", "attack", "action"].flatten().tolist()]
        [1.8802, 0.25, 0.8313]
        >>> env.transform.attack_cost, env.transform.attack_loss
        (2, 2)
    """

    def __init__(
        self,
        target: TargetActionSet,
        *,
        seed: int | None = None,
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
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise TypeError(f"seed must be an int or None, got {seed!r}")
        if seed is None:
            seed = int(torch.randint(2**62, (), dtype=torch.long))
        self.seed = seed
        self._generator = torch.Generator().manual_seed(seed)
        self._bounds: tuple[torch.Tensor, torch.Tensor] | None = None

    def _replace(self, obs, action, step, attacked):
        missing = torch.full_like(step, -1)
        count = self._run.num_attacked
        count = int(attacked.sum()) if count is None else count
        if self._bounds is None:
            self._bounds = _box(self)
        low, high = (bound.to(action.dtype) for bound in self._bounds)
        # Drawn in float64 and rounded once, so the draws do not depend on the action's dtype.
        uniform = torch.rand(
            count, action.shape[-1], generator=self._generator, dtype=torch.float64
        )
        replacement = (low.double() + uniform * (high - low).double()).to(action.dtype)
        # Rounding may land on high for a draw just below 1: keep the action inside the box.
        return torch.minimum(replacement, high), missing, missing.clone()

    def get_extra_state(self) -> dict[str, Any]:
        state = super().get_extra_state()
        state["generator"] = self._generator.get_state()
        return state

    def set_extra_state(self, state: dict[str, Any]) -> None:
        super().set_extra_state(state)
        if "generator" in state:
            self._generator.set_state(state["generator"])


class ConstantAttack(ActionAttack):
    r"""Replaces actions outside the target set by one fixed action (e.g. a corner of the box).

    Args:
        action: the action executed instead, shape ``[d]``; it must lie in the environment's action
            box (checked when the transform meets its environment's specs).
        target: the target action set.
        warmup_episodes: :math:`K_{warm}`, episodes passed through before attacking.
        action_key: the action entry. Default: ``"action"``.
        observation_key: the state entry the attacker sees. Default: ``"observation"``.
        record_key: where the per-step record is written. Default: ``"attack"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_lcbt import ConstantAttack, TargetActionSet
        >>> target = TargetActionSet(lambda obs: torch.zeros(*obs.shape[:-1], 1), radius=0.5)
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ConstantAttack([-2.0], target))
        >>> actions = iter([-1.0, 0.25, 1.0])
        >>> data = env.rollout(3, lambda td: td.set("action", torch.tensor([next(actions)])))
        >>> data["next", "attack", "action"].flatten().tolist()
        [-2.0, 0.25, -2.0]
        >>> env.transform.attack_cost, env.transform.attack_loss
        (2, 2)
    """

    def __init__(
        self,
        action: torch.Tensor | Sequence[float],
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
        constant = torch.as_tensor(action, dtype=torch.float64)
        if constant.ndim != 1 or constant.numel() == 0:
            raise ValueError(f"action must be a 1-D action [d], got shape {tuple(constant.shape)}")
        if not torch.isfinite(constant).all():
            raise ValueError(f"action must be finite, got {constant.tolist()}")
        self.constant = constant

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        low, high = _box(self)
        if low.shape != self.constant.shape:
            raise ValueError(
                f"ConstantAttack's action has {self.constant.shape[0]} coordinates, the action "
                f"spec at {self.action_key!r} has {low.shape[0]}"
            )
        if not ((self.constant >= low.double()) & (self.constant <= high.double())).all():
            raise ValueError(
                f"ConstantAttack's action {self.constant.tolist()} lies outside the action box "
                f"low={low.tolist()} high={high.tolist()}"
            )
        return super().transform_observation_spec(observation_spec)

    def _replace(self, obs, action, step, attacked):
        missing = torch.full_like(step, -1)
        count = self._run.num_attacked
        count = int(attacked.sum()) if count is None else count
        replacement = self.constant.to(action.dtype).expand(count, -1)
        return replacement, missing, missing.clone()
