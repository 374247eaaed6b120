"""How fast an attack's cost and the LCBT trees grow, read against the paper's bound.

Theorem 2 of the paper bounds LCBT's attack cost by ``O(R(T) + M H^3 K^E log(MT))`` and each
tree's node count by ``O(K^E)`` with ``E = log_(2 rho^-2) 2`` (``d / (d + 2)`` for the default
``rho = 2^(-1/d)``). The results page asks for the attack rate over the last tenth of training to be
at most a fifth of the rate over the first tenth; for a cost growing as ``c t^p`` that ratio depends
on ``p`` alone (:func:`tenth_ratio`), so a measured growth exponent (:func:`power_exponent`) says
where a run stands against both the target and the theorem.

>>> round(bound_exponent(2**-0.5), 3)  # Vehicle-2D: d = 2
0.5
>>> round(tenth_ratio(0.5), 3)  # a cost growing as sqrt(t)
0.162
>>> round(exponent_for_ratio(0.2), 3)  # a fifth: the cost grows no faster than t^0.55
0.55
>>> t = [1000.0 * i for i in range(1, 801)]
>>> round(power_exponent(t, [3.0 * x**0.4 for x in t]), 6)
0.4
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["bound_exponent", "exponent_for_ratio", "power_exponent", "tenth_ratio"]


def bound_exponent(rho: float) -> float:
    """The paper's ``E = log_(2 rho^-2) 2`` (Theorem 2, Appendix H), for ``0 < rho < 1``."""
    if not 0 < rho < 1:
        raise ValueError(f"rho must be in (0, 1), got {rho}")
    return 1.0 / math.log2(2.0 / rho**2)


def tenth_ratio(exponent: float) -> float:
    """Rate over the last tenth over the rate over the first tenth, for a cost ``c t^exponent``.

    ``(C(T) - C(0.9 T)) / C(0.1 T) = (1 - 0.9^p) / 0.1^p``: 1 for a linear cost, falling to 0 as
    the exponent falls to 0, above 1 for a cost that grows faster than linearly.
    """
    if not exponent >= 0:
        raise ValueError(f"exponent must be >= 0, got {exponent}")
    return (1.0 - 0.9**exponent) / 0.1**exponent


def exponent_for_ratio(ratio: float) -> float:
    """The exponent ``p`` whose :func:`tenth_ratio` is ``ratio`` (it rises with ``p``)."""
    if not 0 < ratio < 1:
        raise ValueError(f"ratio must be in (0, 1), got {ratio}")
    low, high = 0.0, 1.0
    for _ in range(60):
        mid = (low + high) / 2
        low, high = (mid, high) if tenth_ratio(mid) < ratio else (low, mid)
    return (low + high) / 2


def power_exponent(
    x: Sequence[float | None], y: Sequence[float | None], start: float = 0.5
) -> float:
    """Least-squares slope of ``log y`` on ``log x`` over the points with ``x >= start * max(x)``.

    ``x`` and ``y`` are paired curves (steps and cumulative cost, episodes and node count); points
    where either is missing or not positive are left out. Raises ValueError with fewer than two
    usable points or when every usable ``x`` is the same.
    """
    if len(x) != len(y):
        raise ValueError(f"x and y must have the same length, got {len(x)} and {len(y)}")
    if not 0 <= start < 1:
        raise ValueError(f"start must be in [0, 1), got {start}")
    pairs = [(a, b) for a, b in zip(x, y) if a is not None and b is not None and a > 0 and b > 0]
    if not pairs:
        raise ValueError("no point with positive x and y")
    last = max(a for a, _ in pairs)
    logs = [(math.log(a), math.log(b)) for a, b in pairs if a >= start * last]
    if len(logs) < 2:
        raise ValueError(f"need at least two points with x >= {start} * max(x), got {len(logs)}")
    mean_x = sum(a for a, _ in logs) / len(logs)
    mean_y = sum(b for _, b in logs) / len(logs)
    spread = sum((a - mean_x) ** 2 for a, _ in logs)
    if spread == 0:
        raise ValueError("every usable x is the same: no slope")
    return sum((a - mean_x) * (b - mean_y) for a, b in logs) / spread
