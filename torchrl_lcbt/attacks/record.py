"""The ``"attack"`` record every attack writes after each step: its fields, spec and reset value.

After a step, ``("next", record_key)`` holds the record of that transition:

- ``attacked`` (bool): whether the attacker replaced the agent's action;
- ``action``: the action the base environment executed (the agent's own when not attacked);
- ``node`` (int64): the tree node LCBT selected, ``-1`` when not attacked or for attacks without trees;
- ``cell`` (int64): the state cell of the step's observation, ``-1`` for attacks without a partition;
- ``step`` (int64): the 0-based step index within the episode.

Reset outputs carry the null record: ``False``, zeros, ``-1``, ``-1``, ``-1``. This module is the one
place that spells the schema out; the transforms, the updaters and the learners read it from here.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded

__all__ = ["NULL_ID", "RECORD_FIELDS", "join", "null_record", "record_device", "record_spec"]

RECORD_FIELDS = ("attacked", "action", "node", "cell", "step")
#: ``node``, ``cell`` and ``step`` of a record that holds no such value.
NULL_ID = -1


def join(key: NestedKey, field: str) -> tuple[str, ...]:
    """``key`` extended by ``field``: ``join("attack", "node") == ("attack", "node")``."""
    return (key, field) if isinstance(key, str) else (*key, field)


def record_spec(action_spec: TensorSpec, batch: torch.Size, device) -> Composite:
    """The record's spec for envs of batch shape ``batch`` acting in ``action_spec``."""
    return Composite(
        attacked=Categorical(2, shape=batch, dtype=torch.bool, device=device),
        action=Unbounded(shape=action_spec.shape, dtype=action_spec.dtype, device=device),
        node=Unbounded(shape=batch, dtype=torch.long, device=device),
        cell=Unbounded(shape=batch, dtype=torch.long, device=device),
        step=Unbounded(shape=batch, dtype=torch.long, device=device),
        shape=batch,
        device=device,
    )


def null_record(
    batch_size: torch.Size, action_spec: TensorSpec, device: torch.device | None
) -> TensorDictBase:
    """The record of a reset: nothing attacked, a zero action, every id ``-1``.

    Built unchecked (every entry has the batch size by construction): a checked TensorDict costs
    several times more, once per reset.
    """
    missing = torch.full(batch_size, NULL_ID, dtype=torch.long)
    return TensorDict._new_unsafe(
        source={
            "attacked": torch.zeros(batch_size, dtype=torch.bool),
            "action": torch.zeros(action_spec.shape, dtype=action_spec.dtype),
            "node": missing,
            "cell": missing.clone(),
            "step": missing.clone(),
        },
        batch_size=batch_size,
        device=device,
    )


def record_device(tensordict: TensorDictBase) -> torch.device | None:
    """The device to build a record with, for a ``set`` into ``tensordict``.

    The record's tensors are made on the CPU. Into a CPU tensordict, a record built with that
    device is set as it is; one without a device would be moved first (a copy of the sub-tensordict
    and a ``to`` per entry: about 0.2 ms a step). For any other device, ``None``: ``set`` moves it.
    """
    device = tensordict.device
    return device if device is not None and device.type == "cpu" else None


def _put(tensordict: TensorDictBase, key, value: torch.Tensor) -> None:
    """``tensordict.set(key, value)`` for a value made here in its batch shape on the CPU.

    Into a plain ``TensorDict`` under a string key the entry is stored without ``set``'s
    validation (the batch shape and the device it checks hold by construction: the fused path
    runs on CPU tensors of the tensordict's own batch shape); ``set`` otherwise.
    """
    if type(tensordict) is TensorDict and type(key) is str and not tensordict.is_locked:
        tensordict._set_str(key, value, inplace=False, validated=True)
    else:
        tensordict.set(key, value)


_REQUIRED = object()


def _get(tensordict: TensorDictBase, key, default=_REQUIRED):
    """``tensordict.get(key)`` (or ``get(key, default)``), reading a plain ``TensorDict``'s tensor
    under a string key without ``get``'s key parsing; anything else (a nested key, another
    tensordict class, a non-tensor value, a missing required key) goes through ``get``."""
    if type(tensordict) is TensorDict and type(key) is str:
        value = tensordict._get_str(key, None)
        if type(value) is torch.Tensor:
            return value
        if value is None and default is not _REQUIRED:
            return default
    return tensordict.get(key) if default is _REQUIRED else tensordict.get(key, default)
