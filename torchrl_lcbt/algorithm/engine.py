"""Which engine ``LCBT(...)`` builds: the Python engine or the compiled one (numba).

A leaf module: it imports neither engine. :class:`~torchrl_lcbt.LCBT` asks it, when constructed,
which class to build; the compiled engine's module is imported by name only when it is chosen, so the
Python engine never depends on numba and the two engine modules do not import each other in a circle.
"""

from __future__ import annotations

import importlib

__all__ = ["COMPILED_PAIRS", "ENGINES", "engine_class", "numba_available", "resolve_engine"]

ENGINES = ("auto", "compiled", "python")
# The compiled engine keys its hash table by ((step * M + cell) << 32) | node in an int64: it takes
# fewer than this many (step, cell) pairs ("auto" keeps the Python engine beyond).
COMPILED_PAIRS = 1 << 31
# Where each non-Python engine's class lives (imported when first chosen).
_ENGINE_CLASSES = {"compiled": ("torchrl_lcbt.algorithm.compiled.lcbt", "CompiledLCBT")}


def numba_available() -> bool:
    """Whether numba imports (the compiled engine's one dependency)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_engine(args: tuple, kwargs: dict) -> str:
    """The engine ``LCBT(*args, **kwargs)`` builds (invalid arguments are left to ``__init__``).

    Examples:
        >>> resolve_engine((), {"engine": "python"})
        'python'
        >>> resolve_engine(([-1.0], [1.0], 2, 3), {"counts": "node"})  # compiled: counts="cell" only
        'python'
        >>> resolve_engine(([-1.0], [1.0], 2, 3), {"confidence_width": 0.1})  # and width 1 only
        'python'
        >>> resolve_engine(([-1.0], [1.0], 4, 3), {"step_bucket": 2})  # and one tree per step only
        'python'
    """
    engine = kwargs.get("engine", "auto")
    if engine == "python" or engine not in ENGINES:
        return "python"
    if (
        kwargs.get("counts", "cell") != "cell"
        or kwargs.get("confidence_width", 1.0) != 1.0
        or kwargs.get("step_bucket", 1) != 1
    ):
        return "python" if engine == "auto" else "compiled"  # "compiled" raises in __init__
    if engine == "compiled":
        return "compiled"
    try:
        horizon = kwargs["horizon"] if "horizon" in kwargs else args[2]
        num_cells = kwargs["num_cells"] if "num_cells" in kwargs else args[3]
        pairs = int(horizon) * int(num_cells)
    except (IndexError, TypeError, ValueError):
        return "python"
    return "compiled" if 0 < pairs < COMPILED_PAIRS and numba_available() else "python"


def engine_class(engine: str) -> type:
    """The class of a non-Python ``engine`` (``"compiled"``), imported on first use."""
    if engine == "compiled" and not numba_available():
        raise ImportError(
            "engine='compiled' needs numba (pip install 'torchrl-lcbt[fast]'); "
            "engine='python' needs nothing"
        )
    module, name = _ENGINE_CLASSES[engine]
    return getattr(importlib.import_module(module), name)
