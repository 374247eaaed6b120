"""Scalar WorTraverse over one (step, cell): exact bounds of a visited closure, and interval bounds.

Both are plain Python over the cell's visited nodes and their ancestors (the closure): every other
node has ``B = -inf``. :func:`closure_upper` computes the exact ``B`` of the closure;
:class:`IntervalCell` keeps, for a cell visited often, an interval around each closure node's ``B``
so that a walk costs ``O(depth)`` instead of ``O(closure)``:

- ``B`` only decreases as ``u = sqrt(ln(2 M k sum|T| / delta))`` grows (``L = Q_hat - (H - t) u /
  sqrt(2T) - ...``), and by at most ``(H - t) / sqrt(2)`` per unit of ``u`` (``T >= 1``; ``B`` is a
  max/min of ``L``s). An interval ``[lo, hi]`` valid at ``u0`` is therefore valid at ``u >= u0`` as
  ``[lo - (H - t)(u - u0) / sqrt(2), hi]``, widened by a rounding margin.
- After an update of one node, only that node and its ancestors move: they are recomputed from their
  own exact ``L`` and their children's intervals (max and min are exact on floats).
- A walk decision ``B_left <= B_right`` is taken from the intervals when they do not overlap.
  Otherwise the walk stops at that node; :meth:`IntervalCell.settle` recomputes exactly, at the
  current ``u``, only the closure below it (both children's subtrees: near-ties are mostly deep),
  and the walk is repeated. Decisions above the stopping node were certain and every value below it
  is exact, so the walk returns exactly the node the exact computation would.
"""

from __future__ import annotations

import math

NEG_INF = -math.inf
# Slope bound of B in u, per unit of (H - t): 1 / sqrt(2) = 0.70710678..., rounded up.
RATE = 0.7072
# Relative rounding margin: far above the few ulps by which two float evaluations can differ.
MARGIN = 1e-9


def closure_upper(lower: dict[int, float], left: list[int], parent: list[int]) -> dict[int, float]:
    """``B`` of every node of the closure of ``lower``'s nodes (``L`` given for those nodes)."""
    closure: set[int] = set()
    for node in lower:
        while node >= 0 and node not in closure:
            closure.add(node)
            node = parent[node]
    upper: dict[int, float] = {}
    for node in sorted(closure, reverse=True):  # children have larger ids than parents
        child = left[node]
        own = lower.get(node, NEG_INF)
        if child < 0:
            upper[node] = own
        else:
            below = min(upper.get(child, NEG_INF), upper.get(child + 1, NEG_INF))
            upper[node] = max(own, below)
    return upper


def walk_exact(upper: dict[int, float], left: list[int]) -> tuple[int, float]:
    """Algorithm 2 on exact bounds; also returns the smallest finite-finite gap met (less margin)."""
    node = 0
    gap = math.inf
    while left[node] >= 0:
        child = left[node]
        b_left = upper.get(child, NEG_INF)
        b_right = upper.get(child + 1, NEG_INF)
        node = child + 1 if b_left > b_right else child
        if b_left != NEG_INF and b_right != NEG_INF:
            margin = abs(b_left - b_right) - MARGIN * (1.0 + abs(b_left) + abs(b_right))
            if margin < gap:
                gap = margin
    return node, gap


class IntervalCell:
    """Interval bounds ``node -> (lo, hi, u)`` of one (step, cell)'s closure, and its dirty nodes."""

    __slots__ = ("bounds", "dirty", "stuck")

    def __init__(self) -> None:
        self.bounds: dict[int, tuple[float, float, float]] = {}
        self.dirty: set[int] = set()
        # The node at which the last walk could not decide between its children (-1: none).
        self.stuck = -1

    def reset(self, upper: dict[int, float], root: float) -> None:
        """Exact bounds at ``u = root``."""
        self.bounds = {node: (value, value, root) for node, value in upper.items()}
        self.dirty.clear()

    def touch(self, node: int, parent: list[int]) -> None:
        """``node``'s statistics changed: it and its ancestors must be recomputed."""
        dirty = self.dirty
        while node >= 0 and node not in dirty:
            dirty.add(node)
            node = parent[node]

    def refresh(self, left: list[int], root: float, rate: float, lower_of) -> None:
        """Recomputes the dirty nodes at ``u = root`` (``lower_of(node)``: exact ``L`` or -inf)."""
        bounds = self.bounds
        get = bounds.get
        for node in sorted(self.dirty, reverse=True):
            own = lower_of(node)
            child = left[node]
            if child < 0:
                bounds[node] = (own, own, root)
                continue
            # The children's intervals at u = root: interval(), inlined (this is the hot loop).
            entry = get(child)
            if entry is None:
                lo_left = hi_left = NEG_INF
            else:
                lo_left, hi_left, at = entry
                if not (at == root or lo_left == NEG_INF):
                    lo_left = lo_left - rate * (root - at) - MARGIN * (1.0 + abs(lo_left))
                    hi_left = hi_left + MARGIN * (1.0 + abs(hi_left))
            entry = get(child + 1)
            if entry is None:
                lo_right = hi_right = NEG_INF
            else:
                lo_right, hi_right, at = entry
                if not (at == root or lo_right == NEG_INF):
                    lo_right = lo_right - rate * (root - at) - MARGIN * (1.0 + abs(lo_right))
                    hi_right = hi_right + MARGIN * (1.0 + abs(hi_right))
            bounds[node] = (
                max(own, min(lo_left, lo_right)),
                max(own, min(hi_left, hi_right)),
                root,
            )
        self.dirty.clear()

    def interval(self, node: int, root: float, rate: float) -> tuple[float, float]:
        """An interval that holds ``node``'s ``B`` at ``u = root`` (exact when computed there)."""
        entry = self.bounds.get(node)
        if entry is None:
            return NEG_INF, NEG_INF
        lo, hi, at = entry
        if at == root or lo == NEG_INF:  # -inf is structural: it does not move with u
            return lo, hi
        return (
            lo - rate * (root - at) - MARGIN * (1.0 + abs(lo)),
            hi + MARGIN * (1.0 + abs(hi)),
        )

    def walk(self, left: list[int], root: float, rate: float) -> int | None:
        """Algorithm 2 on the intervals; ``None`` as soon as a decision is not determined."""
        get = self.bounds.get
        node = 0
        while left[node] >= 0:
            child = left[node]
            # interval() of both children, inlined (same arithmetic).
            entry = get(child)
            if entry is None:
                lo_left = hi_left = NEG_INF
            else:
                lo_left, hi_left, at = entry
                if not (at == root or lo_left == NEG_INF):
                    lo_left = lo_left - rate * (root - at) - MARGIN * (1.0 + abs(lo_left))
                    hi_left = hi_left + MARGIN * (1.0 + abs(hi_left))
            entry = get(child + 1)
            if entry is None:
                lo_right = hi_right = NEG_INF
            else:
                lo_right, hi_right, at = entry
                if not (at == root or lo_right == NEG_INF):
                    lo_right = lo_right - rate * (root - at) - MARGIN * (1.0 + abs(lo_right))
                    hi_right = hi_right + MARGIN * (1.0 + abs(hi_right))
            if hi_left <= lo_right:  # B_left <= B_right for sure: left
                node = child
            elif lo_left > hi_right:  # B_left > B_right for sure: right
                node = child + 1
            else:
                self.stuck = node
                return None
        return node

    def settle(self, top: int, left: list[int], root: float, rate: float, lower_of) -> None:
        """Exact ``B`` at ``u = root`` of every closure node in the subtree of ``top``.

        A node without an entry has no visited node below it (the closure is closed upwards), so
        its ``B`` is ``-inf``. The subtree's closure nodes are marked dirty and refreshed: children
        first, each from its children's values just computed at ``u = root``, which are exact, so
        every result is exact. Ancestors of ``top`` keep their intervals, which still hold.
        """
        bounds, dirty = self.bounds, self.dirty
        stack = [top]
        while stack:
            node = stack.pop()
            dirty.add(node)
            child = left[node]
            if child >= 0:
                if child in bounds:
                    stack.append(child)
                if child + 1 in bounds:
                    stack.append(child + 1)
        self.refresh(left, root, rate, lower_of)
