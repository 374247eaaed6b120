"""Atomic checkpoints that let ``--resume`` continue a killed run exactly where it stopped.

A checkpoint is taken between two collected batches. It holds:

- ``format``: :data:`FORMAT`, the layout's version. A checkpoint of another layout (one written by
  the TorchRL-trainer versions of ``lcbt-train``, which have no ``format``) is refused with a
  one-line message instead of half-loading;
- ``modules``: the ``state_dict`` of what the loop trains: the loss module (networks and target
  networks, SAC's temperature), the optimiser, the replay buffer (content, write cursor, sampler);
- ``collector``: TorchRL's ``collector.state_dict()``: frame count, policy with its exploration
  buffers, and every env transform's state_dict, the attack's included (counters ``|tau|``,
  ``|alpha|``, ``k``, attack time, trees and statistics);
- what TorchRL's collector state leaves out because it is "not generally serializable": the
  collector's pending step (the observation of every env, its OU noise and episode reward) and
  the base environment's own state (its tensors, e.g. position and step count, and its start-state
  RNG).
  Without them a resumed run would start fresh episodes while the attack still counts the old
  ones' steps; with them the interrupted episode goes on and no attack statistic is lost or counted
  twice;
- the global RNG states and the run's own records (:class:`torchrl_lcbt.trainers.monitor.RunMonitor`).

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
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, TransformedEnv
from torchrl_lcbt.trainers.config import ConfigError

__all__ = [
    "FORMAT",
    "ResumableEnv",
    "load_checkpoint",
    "pending_step",
    "restore_pending_step",
    "load_env_runtime_state",
    "load_rng_state",
    "env_runtime_state",
    "rng_state",
    "save_checkpoint",
]


FORMAT = 2
"""The checkpoint layout written by the explicit loops (``trainers/<algo>.py``)."""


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
    """Reads a checkpoint written by :func:`save_checkpoint` with this version's :data:`FORMAT`.

    ``weights_only=False``: the file holds TensorDicts and RNG states written by this package; do
    not resume from run folders you did not create.

    Raises:
        ConfigError: (one line) when the file cannot be read (truncated, not a checkpoint) or was
            written with another layout.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a truncated or foreign file: any unpickling error
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"{path} is not a readable checkpoint ({reason})") from None
    if not isinstance(state, dict) or "format" not in state:
        raise ConfigError(
            f"{path} was written by an older lcbt-train (TorchRL trainers, no checkpoint format); "
            "this version cannot continue it: start a new run, or finish it with the version "
            "that started it"
        )
    if state["format"] != FORMAT:
        raise ConfigError(
            f"{path} has checkpoint format {state['format']!r}; this version reads format {FORMAT}"
        )
    return state


class ResumableEnv(TransformedEnv):
    """The training env, able to hand back the step the collector will act on next.

    TorchRL's collector carries that step (every env's observation, the exploration noise's state,
    the episode reward so far) from batch to batch, and ``collector.state_dict()`` leaves it out.
    It is what :meth:`step_and_maybe_reset` (or the first :meth:`reset`) last returned, so this env
    keeps a reference to it; :meth:`resume_at` makes the next :meth:`reset` return a saved one
    instead of starting new episodes, which ``collector.reset()`` then puts in the carrier. Both
    are public methods of the env and the collector: no private collector state is read or set.

    Examples:
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import RewardSum
        >>> from torchrl_lcbt.envs import make_env
        >>> env = ResumableEnv(make_env("slider", batch_size=(2,), seed=0), RewardSum())
        >>> collector = Collector(env, None, frames_per_batch=4, total_frames=8)
        >>> _ = next(iter(collector))
        >>> saved = env.pending_step()
        >>> env.resume_at(saved)
        >>> collector.reset()
        >>> bool((env.pending_step()["observation"] == saved["observation"]).all())
        True
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("auto_unwrap", False)
        super().__init__(*args, **kwargs)
        self._last: TensorDictBase | None = None
        self._resume: TensorDictBase | None = None

    def reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._resume is not None:
            step, self._resume = self._resume, None
        else:
            step = super().reset(tensordict, **kwargs)
        self._last = step
        return step

    def step_and_maybe_reset(
        self, tensordict: TensorDictBase
    ) -> tuple[TensorDictBase, TensorDictBase]:
        out, self._last = super().step_and_maybe_reset(tensordict)
        return out, self._last

    def pending_step(self) -> TensorDictBase:
        """A copy of the step the collector acts on next (raises before the first reset)."""
        if self._last is None:
            raise RuntimeError("ResumableEnv.pending_step: the env was never reset")
        return self._last.clone()

    def resume_at(self, step: TensorDictBase) -> None:
        """Makes the next :meth:`reset` return ``step`` (on the env's device), touching no env."""
        self._resume = step.to(self.device) if self.device is not None else step.clone()


def pending_step(collector: Collector) -> TensorDictBase:
    """The step a single-process collector will act on next (its env is a :class:`ResumableEnv`)."""
    return _resumable(collector).pending_step()


def restore_pending_step(collector: Collector, step: TensorDictBase) -> None:
    """Puts back what :func:`pending_step` returned: ``collector.reset()`` on that step.

    Call it before ``collector.load_state_dict``, which then gives the carried step fresh
    trajectory ids as it does on any load.
    """
    _resumable(collector).resume_at(step)
    collector.reset()


def _resumable(collector: Collector) -> ResumableEnv:
    env = collector.env
    if not isinstance(env, ResumableEnv):
        raise TypeError(
            f"checkpoints need the collector's env to be a ResumableEnv, got {type(env).__name__}"
        )
    return env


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
        value = value.to(base.device) if base.device is not None else value.clone()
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
