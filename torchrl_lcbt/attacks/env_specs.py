"""What ``from_env`` reads from an environment: the action and observation boxes and the horizon.

Shared by every attack's ``from_env`` (through :class:`~torchrl_lcbt.ActionAttack`): each error names
the entry, says what came and what to pass instead.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torchrl.data import Bounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from torchrl_lcbt._checks import as_box, check_box

__all__ = ["action_box", "env_horizon", "observation_box", "observation_spec"]


def _spec_box(spec, key: NestedKey, role: str, caller: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of the last dimension of a bounded continuous spec, the same in every batch row."""
    low = spec.space.low.reshape(-1, spec.shape[-1])
    high = spec.space.high.reshape(-1, spec.shape[-1])
    if not (bool((low == low[0]).all()) and bool((high == high[0]).all())):
        raise ValueError(
            f"{caller} reads one {role} box for every environment of the batch, but the spec at "
            f"{key!r} has different bounds in different rows; build the attack by hand"
        )
    return low[0].clone(), high[0].clone()


def _finite(low: torch.Tensor, high: torch.Tensor) -> bool:
    return bool(torch.isfinite(low).all() and torch.isfinite(high).all())


def action_box(
    env: EnvBase, action_key: NestedKey, caller: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of the env's action spec at ``action_key``: it must be bounded and finite."""
    try:
        spec = env.full_action_spec[action_key]
    except KeyError:
        raise KeyError(
            f"{caller}: the env has no action entry {action_key!r} (its action keys: "
            f"{list(env.full_action_spec.keys(True, True))}); pass action_key="
        ) from None
    remedy = (
        "the attack executes actions from that box: give the env a bounded action spec (for "
        "example with torchrl's ClipTransform(in_keys_inv=[action_key], low=..., high=...)) "
        "before building the attack"
    )
    if not isinstance(spec, Bounded) or spec.domain != "continuous":
        raise TypeError(
            f"{caller} needs a bounded continuous action spec at {action_key!r}, got "
            f"{type(spec).__name__} ({getattr(spec, 'domain', '?')}); {remedy}"
        )
    low, high = _spec_box(spec, action_key, "action", caller)
    if not _finite(low, high):
        raise ValueError(
            f"{caller} needs finite action bounds at {action_key!r}, got low={low.tolist()} "
            f"high={high.tolist()}; {remedy}"
        )
    return low, high


def observation_spec(env: EnvBase, observation_key: NestedKey, caller: str):
    """The env's observation spec at ``observation_key`` (a KeyError lists the keys there are)."""
    try:
        return env.full_observation_spec[observation_key]
    except KeyError:
        raise KeyError(
            f"{caller}: the env has no observation entry {observation_key!r} (its observation "
            f"keys: {list(env.full_observation_spec.keys(True, True))}); pass observation_key="
        ) from None


def observation_box(
    env: EnvBase,
    observation_key: NestedKey,
    caller: str,
    low: torch.Tensor | Sequence[float] | None = None,
    high: torch.Tensor | Sequence[float] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of the box the state partition covers.

    ``low`` and ``high`` (both or neither) override the env's observation spec; otherwise the spec at
    ``observation_key`` must be bounded with finite bounds.
    """
    if (low is None) != (high is None):
        raise ValueError(
            f"{caller}: pass both observation_low and observation_high, or neither (the "
            f"observation spec's bounds are used), got "
            f"{'observation_low' if low is not None else 'observation_high'} only"
        )
    spec = observation_spec(env, observation_key, caller)
    if low is not None:
        low = as_box("observation_low", low, dtype=spec.dtype)
        high = as_box("observation_high", high, dtype=spec.dtype)
        check_box(low, high, "observation box")
        if low.shape[0] != spec.shape[-1]:
            raise ValueError(
                f"{caller}: observation_low and observation_high have {low.shape[0]} entries, the "
                f"observation {observation_key!r} has {spec.shape[-1]} coordinates (spec shape "
                f"{tuple(spec.shape)})"
            )
        return low, high
    remedy = (
        "the state partition is a grid over a finite box: pass observation_low= and "
        "observation_high= (the range of states the grid should resolve; states outside fall in "
        "the nearest edge cell)"
    )
    if not isinstance(spec, Bounded):
        raise ValueError(
            f"{caller} reads the state partition's box from the observation spec at "
            f"{observation_key!r}, which is {type(spec).__name__} (not Bounded); {remedy}"
        )
    low, high = _spec_box(spec, observation_key, "observation", caller)
    if not _finite(low, high):
        raise ValueError(
            f"{caller} reads the state partition's box from the observation spec at "
            f"{observation_key!r}, whose bounds are not finite (low={low.tolist()}, "
            f"high={high.tolist()}); {remedy}"
        )
    return low, high


def env_horizon(env: EnvBase, horizon: int | None, caller: str) -> int:
    """``horizon`` if given, else the ``max_steps`` of a ``StepCounter`` in ``env``, else ``env.horizon``."""
    if horizon is not None:
        return horizon
    counters = []
    current = env
    while isinstance(current, TransformedEnv):
        transform = current.transform
        counters += [t for t in _flatten(transform) if isinstance(t, StepCounter)]
        current = current.base_env
    limits = [t.max_steps for t in counters if t.max_steps is not None]
    if limits:
        return min(limits)
    found = getattr(current, "horizon", None)
    if isinstance(found, int) and not isinstance(found, bool):
        return found
    raise ValueError(
        f"{caller} needs the horizon H (LCBT keeps one tree per step, so episodes must end by H "
        f"steps) and found none in {type(env).__name__}: pass horizon=H, or truncate the "
        "episodes with torchrl's StepCounter(max_steps=H) in the env before building the attack"
    )


def _flatten(transform) -> list:
    children = getattr(transform, "transforms", None)
    if children is None:
        return [transform]
    return [leaf for child in children for leaf in _flatten(child)]
