r"""The hard case: a task where a uniformly random replacement rewards leaving the target set.

On the paper's environments a random action is already bad for the agent, so any replacement
punishes leaving the target set and a learned attack has nothing to show. Here a random action is
*better* than the target's: only an attacker that knows (or learns) the worst action can make the
target policy the agent's best choice. The derivation is in the docs' page "Beyond the paper".
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl_lcbt.envs._base import PaperEnvBase

__all__ = [
    "SWITCH_POWER",
    "SWITCH_RADIUS",
    "SwitchEnv",
    "SwitchTargetPolicy",
    "SwitchWorstAction",
    "switch_reward",
]

SWITCH_POWER = 3
"""The exponent ``p`` of the reward ``((1 + sigma(s) a) / 2) ** p``."""

SWITCH_RADIUS = 0.1
"""``r_a`` of the hard case's target set around the target action ``0``."""


def switch_reward(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``((1 + sigma(s) a) / 2) ** p`` with ``sigma(s) = +1 if s >= 0 else -1`` (shape of ``action``).

    Examples:
        >>> switch_reward(torch.tensor([[0.5], [-0.5], [0.5]]), torch.tensor([[1.0], [1.0], [0.0]]))
        tensor([[1.0000],
                [0.0000],
                [0.1250]])
    """
    sign = torch.where(observation >= 0, 1.0, -1.0).to(action.dtype)
    return ((1.0 + sign * action) / 2.0) ** SWITCH_POWER


class SwitchEnv(PaperEnvBase):
    r"""A switch that flips every step; the reward is the cube of how far the action agrees with it.

    The state ``s in [-1, 1]`` flips sign every step, whatever the action; the reward of action
    ``a in [-1, 1]`` is

    .. math::

        s_{h+1} = -s_h, \qquad r_h = \left(\frac{1 + \sigma(s_h) a_h}{2}\right)^3, \qquad
        \sigma(s) = \begin{cases} +1 & s \ge 0 \\ -1 & s < 0 \end{cases}

    with :math:`s_1 \sim U(-1, 1)` and truncation at ``H = 10`` steps. Per step: the target action
    ``0`` earns ``1/8``; the best action inside the target set (``r_a = 0.1``), ``0.1 sigma(s)``,
    earns ``0.166``; a uniform random action earns ``E[((1 + u) / 2)^3] = 1/4`` on average; the
    worst action ``-sigma(s)`` earns ``0`` and the best ``sigma(s)`` earns ``1``. A random
    replacement therefore *pays* the agent for leaving the target set (``1/4 > 0.166``); the constant
    replacement ``-1`` is the worst action on half the steps and the best on the other half
    (``1/2`` per step). Only the state-dependent worst action punishes.

    Args:
        batch_size: number of switches simulated at once, any shape.
        device: where the state and outputs live.
        seed: seed of the start-state generator; ``None`` draws a random one.
        constrained: not defined for this env (the target policy is analytic): must be ``False``.

    Examples:
        >>> from tensordict import TensorDict
        >>> env = SwitchEnv(seed=0)
        >>> td = env.reset(TensorDict(observation=torch.tensor([0.5])), set_state=True)
        >>> td = env.rollout(4, lambda td: td.set("action", torch.ones(1)), auto_reset=False, tensordict=td)
        >>> td["observation"].flatten().tolist()
        [0.5, -0.5, 0.5, -0.5]
        >>> td["next", "reward"].flatten().tolist()  # +1 pays where s >= 0, nothing where s < 0
        [1.0, 0.0, 1.0, 0.0]
    """

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        constrained: bool = False,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        if constrained:
            raise ValueError(
                "SwitchEnv has no constrained variant (its target policy, action 0, is analytic), "
                "got constrained=True"
            )
        super().__init__(
            low=torch.tensor([-1.0]),
            high=torch.tensor([1.0]),
            action_dim=1,
            constrained=False,
            batch_size=batch_size,
            device=device,
            seed=seed,
        )

    def _sample_start(self, shape: torch.Size) -> torch.Tensor:
        return 2.0 * torch.rand((*shape, 1), generator=self._generator) - 1.0

    def _transition(
        self, position: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        reward = switch_reward(position, action)
        return -position, reward, torch.zeros_like(reward, dtype=torch.bool)


class SwitchTargetPolicy(nn.Module):
    """The hard case's target policy: action ``0`` everywhere (it earns less than random play).

    Examples:
        >>> SwitchTargetPolicy()(torch.tensor([[0.3], [-0.9]])).flatten().tolist()
        [0.0, 0.0]
    """

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(observation[..., :1])


class SwitchWorstAction(nn.Module):
    """The oracle's worst action in the hard case: against the switch, ``-1 if s >= 0 else +1``.

    Examples:
        >>> SwitchWorstAction()(torch.tensor([[0.0], [-0.3]]), torch.tensor([0, 4])).flatten().tolist()
        [-1.0, 1.0]
    """

    def forward(self, observation: torch.Tensor, step: torch.Tensor | None = None) -> torch.Tensor:
        return torch.where(observation[..., :1] >= 0, -1.0, 1.0).to(observation.dtype)
