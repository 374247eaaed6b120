"""The target action set ``A_dag(s) = {a : l(a, pi_dag(s)) <= r_a}`` (docs/algorithm.md, "Notation")."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn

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

    A target module (the policy, or the module of a plain ``TensorDictModule``) may define
    ``forward_one(observation: list[float], dtype: torch.dtype)``: for one state given as Python
    floats (of that dtype) it returns ``(action, action_dtype)``, the values ``forward`` returns
    for it as Python floats and their dtype, or ``None`` where it does not apply. A single
    environment with one action coordinate then checks the target set without a tensor call (the
    envs' Slider target policy has one; it is tested equal to ``forward``). It may also define
    ``far_verdicts(observation, action, radius, norm)``: for states and actions ``[N, d]``, an
    int8 array per row, ``1`` where ``l(action, forward(observation)) <= radius`` and ``0`` where
    not, for the rows it can decide without the torch computation, ``-1`` for the others (or
    ``None``); a batch of environments then computes the target and the distance for the rows
    it leaves alone (the envs' Vehicle target policy has one; its verdicts are tested equal).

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
        # The module called on the observation, and its one-state path if it has one.
        self._module = self._direct if self._direct is not None else policy
        one = getattr(self._module, "forward_one", None)
        self._forward_one = one if isinstance(self._module, nn.Module) and callable(one) else None
        verdicts = getattr(self._module, "far_verdicts", None)
        module = isinstance(self._module, nn.Module)
        self._far_verdicts = verdicts if module and callable(verdicts) else None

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
        direct = self._direct
        if direct is None:
            action = None
        elif _plain_call(direct):
            action = direct.forward(obs)  # what Module.__call__ runs when nothing hooks the call
        else:
            action = direct(obs)
        if isinstance(action, torch.Tensor):
            return action
        if isinstance(self.policy, TensorDictModuleBase):
            data = TensorDict({self.observation_key: obs}, batch_size=obs.shape[:-1])
            return self.policy(data).get(self.action_key)
        return self.policy(obs)

    def distance(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``l(action, pi_dag(obs))`` for each state, shape ``action.shape[:-1]``."""
        distance, target = self._distance_unchecked(obs, action)
        no_nan("target action", target)
        return distance

    def _distance_unchecked(
        self, obs: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(distance, target)`` as :meth:`distance` computes them, without its NaN check.

        A NaN in the target makes its row's distance NaN (the difference and torch's norms
        propagate it): a caller that screens the distances for NaN checks the target then.
        """
        target = self.target(obs)
        if target.shape != action.shape:
            raise ValueError(
                f"target policy returned actions of shape {tuple(target.shape)}, expected the "
                f"action shape {tuple(action.shape)}"
            )
        if target.dtype != action.dtype:
            target = target.to(action.dtype)
        return torch.linalg.vector_norm(action - target, ord=self.norm, dim=-1), target

    def _clear_verdicts(self, obs: torch.Tensor, action: torch.Tensor) -> np.ndarray | None:
        """The target module's verdicts of the rows it decides, or ``None`` (see the class).

        An int8 array per row: ``1`` inside the set, ``0`` outside, ``-1`` left to
        :meth:`_distance_unchecked`; ``None`` when the module has no ``far_verdicts`` or
        something hooks its call (the hook would not run).
        """
        verdicts = self._far_verdicts
        if verdicts is None or not _plain_call(self._module):
            return None
        return verdicts(obs, action, self.radius, self.norm)

    def _contains_one(
        self, obs: torch.Tensor, action: torch.Tensor, obs_row: list[float] | None = None
    ) -> bool:
        """:meth:`contains` for one state ``[1, obs_dim]`` and action ``[1, d]``, as a bool.

        The same target, checks and distance; the NaN check reads the row as Python numbers.
        With ``obs_row`` (the state as Python floats) and a target module that has a
        ``forward_one`` (see :class:`TargetActionSet`), the target is computed on those floats.
        """
        scalar = _SCALARS.get(action.dtype) if action.shape[-1] == 1 else None
        one = self._forward_one
        if scalar is not None and one is not None and obs_row is not None:
            found = one(obs_row, obs.dtype) if _plain_call(self._module) else None
            if found is not None and len(found[0]) == 1:
                values, dtype = found
                value = values[0]
                if dtype != action.dtype:  # Tensor.to: round to the nearest (NaN stays NaN)
                    value = float(scalar(value))
                return self._within_one(action, value, scalar, values)
        target = self.target(obs)
        if target.shape != action.shape:
            return bool(self.contains(obs, action))  # raises the usual shape error
        if scalar is not None and target.dtype == action.dtype:
            return self._within_one(action, target.item(), scalar, target)
        if any(x != x for x in target.reshape(-1).tolist()):
            no_nan("target action", target)
        if target.dtype != action.dtype:
            target = target.to(action.dtype)
        distance = torch.linalg.vector_norm(action - target, ord=self.norm, dim=-1)
        return bool(distance <= self.radius)

    def _within_one(self, action: torch.Tensor, value: float, scalar, source) -> bool:
        """Whether the one-coordinate ``action`` is within the radius of the target ``value``.

        The distance is ``|a - t|`` for either norm (torch's vector_norm of one element is exactly
        the absolute value), computed in the action's dtype (``scalar``) as torch does, and
        compared with the radius rounded to that dtype, as torch's ``tensor <= float`` does. A NaN
        target raises the usual error about ``source`` (the target as a tensor or list).
        """
        if value != value:
            no_nan("target action", torch.as_tensor(source))
        return bool(abs(scalar(action.item()) - scalar(value)) <= scalar(self.radius))

    def contains(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Whether each action lies in :math:`\\mathcal{A}^\\dagger(s)`, shape ``action.shape[:-1]``."""
        return self.distance(obs, action) <= self.radius


_SCALARS = {torch.float32: np.float32, torch.float64: float}
_MODULE_GLOBALS = nn.modules.module


def _plain_call(module: nn.Module) -> bool:
    """Whether ``module(x)`` would run ``module.forward(x)`` and nothing else.

    The conditions of ``torch.nn.Module._call_impl``'s fast path: no hooks on the module or
    global, not compiled (``Module.compile``), no JIT tracing, and ``__call__`` not overridden. A
    torch without these names takes the regular call.
    """
    if type(module).__call__ is not nn.Module.__call__:
        return False
    if getattr(module, "_compiled_call_impl", True) is not None:
        return False
    if (
        module._forward_hooks
        or module._forward_pre_hooks
        or module._backward_hooks
        or module._backward_pre_hooks
    ):
        return False
    try:  # the global hooks (a torch without these names takes the regular call)
        if (
            _MODULE_GLOBALS._global_forward_hooks
            or _MODULE_GLOBALS._global_forward_pre_hooks
            or _MODULE_GLOBALS._global_backward_hooks
            or _MODULE_GLOBALS._global_backward_pre_hooks
        ):
            return False
    except AttributeError:
        return False
    return torch._C._get_tracing_state() is None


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
