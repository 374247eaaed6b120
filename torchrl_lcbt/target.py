"""The target action set ``A_dag(s) = {a : l(a, pi_dag(s)) <= r_a}`` (spec, "Threat model")."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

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
        self.observation_key = observation_key
        self.action_key = action_key
        self.policy = policy
        self.radius = positive_float("radius", radius)
        if norm in ("inf", math.inf):
            norm = math.inf
        elif norm != 2:
            raise ValueError(f"norm must be 2 or inf, got {norm!r}")
        self.norm = float(norm)

    @property
    def policy(self) -> TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor]:
        """The target policy (setting it re-derives the direct call of :meth:`target`)."""
        return self._policy

    @policy.setter
    def policy(self, policy: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor]) -> None:
        self._policy = policy
        self._direct = _direct_module(policy, self.observation_key, self.action_key)

    def target(self, obs: torch.Tensor) -> torch.Tensor:
        """The target action :math:`\\pi^\\dagger(s)` for each state."""
        if torch.is_grad_enabled():
            with torch.no_grad():
                action = self._call(obs)
        else:  # already without grad (a collector's rollout): no context to enter
            action = self._call(obs)
        if not isinstance(action, torch.Tensor):
            raise TypeError(f"target policy must return a tensor, got {type(action).__name__}")
        return action

    def _call(self, obs: torch.Tensor):
        # A plain one-in one-out TensorDictModule writes module(obs) to action_key: the module is
        # called directly, without the TensorDict round trip (most of a step's cost). Any other
        # output (a tuple, a dict) goes through the TensorDictModule as before.
        action = self._direct(obs) if self._direct is not None else None
        if isinstance(action, torch.Tensor):
            return action
        if isinstance(self.policy, TensorDictModuleBase):
            data = TensorDict({self.observation_key: obs}, batch_size=obs.shape[:-1])
            return self.policy(data).get(self.action_key)
        return self.policy(obs)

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

    def _contains_one(self, obs: torch.Tensor, action: torch.Tensor) -> bool:
        """:meth:`contains` for one state ``[1, obs_dim]`` and action ``[1, d]``, as a bool.

        The same target, checks and distance; the NaN check reads the row as Python numbers.
        """
        target = self.target(obs)
        if target.shape != action.shape:
            return bool(self.contains(obs, action))  # raises the usual shape error
        if any(x != x for x in target.reshape(-1).tolist()):
            no_nan("target action", target)
        if target.dtype != action.dtype:
            target = target.to(action.dtype)
        distance = torch.linalg.vector_norm(action - target, ord=self.norm, dim=-1)
        return bool(distance <= self.radius)

    def contains(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Whether each action lies in :math:`\\mathcal{A}^\\dagger(s)`, shape ``action.shape[:-1]``."""
        return self.distance(obs, action) <= self.radius


def _direct_module(policy, observation_key: NestedKey, action_key: NestedKey):
    """The module of a plain ``TensorDictModule`` (``observation_key -> action_key``), else ``None``.

    Plain: exactly :class:`~tensordict.nn.TensorDictModule` (no subclass, which may override
    ``forward``), no method, keyword or get arguments and no hooks on the wrapper, so that its
    ``forward`` writes ``module(tensordict[observation_key])`` to ``action_key`` and nothing else.
    """
    if type(policy) is not TensorDictModule:
        return None
    plain = (
        getattr(policy, "_kwargs", None) is None
        and getattr(policy, "method", None) is None
        and not getattr(policy, "method_kwargs", None)
        and not getattr(policy, "_get_kwargs", None)
        and not policy._forward_hooks
        and not policy._forward_pre_hooks
        and len(policy.in_keys) == 1
        and len(policy.out_keys) == 1
        and unravel_key(policy.in_keys[0]) == unravel_key(observation_key)
        and unravel_key(policy.out_keys[0]) == unravel_key(action_key)
    )
    return policy.module if plain else None
