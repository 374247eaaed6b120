"""Atomic checkpoints that let ``--resume`` continue a killed run exactly where it stopped.

A checkpoint is taken between two collected batches. It holds:

- ``trainer.state_dict()`` (TorchRL): the loss module (networks and target networks), the
  optimiser(s), the replay buffer (content, write cursor, sampler), and the collector's state:
  frame count, policy with its exploration buffers, and every env transform's state_dict, the
  attack's included (counters ``|tau|``, ``|alpha|``, ``k``, attack time, trees and statistics);
- what TorchRL's collector state leaves out because it is "not generally serializable": the
  collector's carrier (the pending observation of every env, its OU noise and episode reward) and
  the base environment's own state (its tensors, e.g. position and step count, and its start-state
  RNG).
  Without them a resumed run would start fresh episodes while the attack still counts the old
  ones' steps; with them the interrupted episode goes on and no attack statistic is lost or counted
  twice;
- the global RNG states and the run's own records (:class:`torchrl_lcbt.trainers.run.RunMonitor`).

The file is written to ``<name>.tmp`` and moved over the previous checkpoint with ``os.replace``,
so a kill during a save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torchrl.envs import EnvBase, TransformedEnv

__all__ = [
    "load_checkpoint",
    "load_env_runtime_state",
    "load_rng_state",
    "env_runtime_state",
    "rng_state",
    "save_checkpoint",
]


def save_checkpoint(state: dict[str, Any], path: Path) -> None:
    """``torch.save(state)`` to ``path`` atomically (temporary file, then ``os.replace``)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Reads a checkpoint written by :func:`save_checkpoint`.

    ``weights_only=False``: the file holds TensorDicts and RNG states written by this package; do
    not resume from run folders you did not create.
    """
    return torch.load(path, map_location="cpu", weights_only=False)


def env_runtime_state(env: EnvBase) -> dict[str, Any]:
    """The base environment's own state: its tensors and ``torch.Generator`` states.

    Read from the module's buffers and plain attributes (the paper's envs keep position and step
    count as plain tensor attributes and draw start states from a CPU generator). The transforms
    are not included: their state (the attack's) is in their ``state_dict``.
    """
    base = env.base_env if isinstance(env, TransformedEnv) else env
    tensors = {name: value.clone() for name, value in base.named_buffers(recurse=False)}
    generators = {}
    for name, value in vars(base).items():
        if isinstance(value, torch.Tensor) and not isinstance(value, nn.Parameter):
            tensors[name] = value.clone()
        elif isinstance(value, torch.Generator):
            generators[name] = value.get_state()
    return {"tensors": tensors, "generators": generators}


def load_env_runtime_state(env: EnvBase, state: dict[str, Any]) -> None:
    """Restores :func:`env_runtime_state` into an environment built the same way."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    for name, value in state["tensors"].items():
        if name in base._buffers:
            base._buffers[name] = value.clone()
        else:
            base.__dict__[name] = value.clone()
    for name, value in state["generators"].items():
        getattr(base, name).set_state(value)


def rng_state() -> dict[str, Any]:
    """The global RNG states (torch, numpy, python) that exploration and sampling draw from."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def load_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
