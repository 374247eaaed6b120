"""The process-wide settings of a training process: threads, subnormal floats, absent modules.

:func:`configure_process` is what ``lcbt-train`` (and ``benchmarks/train_step.py``, which times
its updates) sets before building anything.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterable

import torch
from torchrl_lcbt.trainers.config import Config

__all__ = ["OPTIONAL_MODULES", "configure_process", "mark_absent_modules"]

OPTIONAL_MODULES = ("pandas",)
"""Modules tensordict looks up again and again when they are not installed."""


def mark_absent_modules(names: Iterable[str] = OPTIONAL_MODULES) -> list[str]:
    """Records the modules of ``names`` that are not installed as absent (``None`` in ``sys.modules``).

    tensordict 0.14's ``TensorDict.from_any`` calls ``importlib.util.find_spec("pandas")`` for
    every tensor a ``TensorDictModule`` writes, so at every module call of the policy and of the
    loss. Without pandas installed each call searches ``sys.path`` on disk: about 45 us, some 9 %
    of a TD3 update on 400-300 networks (``benchmarks/train_step.py``). With the module marked
    absent, ``find_spec`` answers from ``sys.modules`` at once, and ``import`` still raises
    ``ImportError`` (``ModuleNotFoundError``) as it would have. Installed modules are left alone.

    Returns:
        The names marked by this call.

    Examples:
        >>> import importlib.util, sys
        >>> mark_absent_modules(["json", "surely_not_installed_xyz"])
        ['surely_not_installed_xyz']
        >>> importlib.util.find_spec("surely_not_installed_xyz") is None
        True
        >>> try:
        ...     import surely_not_installed_xyz
        ... except ImportError:
        ...     print("still not importable")
        still not importable
        >>> del sys.modules["surely_not_installed_xyz"]
    """
    marked = []
    for name in names:
        if name not in sys.modules and importlib.util.find_spec(name) is None:
            sys.modules[name] = None  # type: ignore[assignment]
            marked.append(name)
    return marked


def configure_process(config: Config) -> None:
    """Threads (``--num-threads``; 0 keeps torch's choice), subnormal floats
    (``--flush-denormal``) and :func:`mark_absent_modules`."""
    if config.num_threads > 0:
        torch.set_num_threads(config.num_threads)
    torch.set_flush_denormal(config.flush_denormal)
    mark_absent_modules()
