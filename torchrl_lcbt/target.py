"""The target action set ``A_dag(s) = {a : l(a, pi_dag(s)) <= r_a}`` (spec, "Threat model")."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_lcbt._checks import no_nan, positive_float

__all__ = ["TargetActionSet"]


class TargetActionSet:
    r"""Actions within ``radius`` of the target policy's action.

    Args:
        policy: the target policy :math:`\pi^\dagger`: a ``TensorDictModule`` reading
            ``observation_key`` and writing ``action_key``, or any callable mapping observations
            ``[*B, obs_dim]`` to actions ``[*B, d]``. It is called under ``torch.no_grad()``.
        radius: :math:`r_a > 0`.
        norm: the distance ``l``: ``2`` (Euclidean, default) or ``inf`` (L-infinity).
        observation_key: where a TensorDictModule policy reads the state.
        action_key: where a TensorDictModule policy writes its action.

    Examples:
        >>> import torch
        >>> targets = TargetActionSet(lambda obs: -obs, radius=0.1)
        >>> obs = torch.tensor([[0.5], [0.25]])
        >>> targets.target(obs).tolist()
        [[-0.5], [-0.25]]
        >>> targets.contains(obs, torch.tensor([[-0.45], [0.25]])).tolist()
        [True, False]
    """

    def __init__(
        self,
        policy: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
        radius: float,
        norm: float | int | str = 2,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
    ) -> None:
        if not callable(policy):
            raise TypeError(f"policy must be a TensorDictModule or a callable, got {type(policy)}")
        self.policy = policy
        self.radius = positive_float("radius", radius)
        if norm in ("inf", math.inf):
            norm = math.inf
        elif norm != 2:
            raise ValueError(f"norm must be 2 or inf, got {norm!r}")
        self.norm = float(norm)
        self.observation_key = observation_key
        self.action_key = action_key

    def target(self, obs: torch.Tensor) -> torch.Tensor:
        """The target action :math:`\\pi^\\dagger(s)` for each state."""
        with torch.no_grad():
            if isinstance(self.policy, TensorDictModuleBase):
                data = TensorDict({self.observation_key: obs}, batch_size=obs.shape[:-1])
                action = self.policy(data).get(self.action_key)
            else:
                action = self.policy(obs)
        if not isinstance(action, torch.Tensor):
            raise TypeError(f"target policy must return a tensor, got {type(action).__name__}")
        return action

    def distance(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``l(action, pi_dag(obs))`` for each state, shape ``action.shape[:-1]``."""
        target = self.target(obs)
        if target.shape != action.shape:
            raise ValueError(
                f"target policy returned actions of shape {tuple(target.shape)}, expected the "
                f"action shape {tuple(action.shape)}"
            )
        no_nan("target action", target)
        return torch.linalg.vector_norm(action - target.to(action.dtype), ord=self.norm, dim=-1)

    def contains(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Whether each action lies in :math:`\\mathcal{A}^\\dagger(s)`, shape ``action.shape[:-1]``."""
        return self.distance(obs, action) <= self.radius
