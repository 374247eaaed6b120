"""Checks of an LCBT state before it is installed, shared by both engines.

Every way into the attack state (:meth:`LCBT.load_state_dict` of either engine, the shared-state
receivers, the transforms' extra state) goes through :func:`check_lcbt_state` first: a state is
installed only once all of it is known to be one the engines could have produced themselves, so a
refused state leaves the attack exactly as it was, and no state can make a compiled kernel read out
of bounds or a tree walk loop forever.

What is checked, entry by entry: the keys, that each value is a tensor of the expected dtype and
shape, the ``shape`` and ``step_bucket`` entries against the LCBT (a state without ``step_bucket``,
saved before the option existed, is one of ``step_bucket=1``), that there is one tree per block of
``step_bucket`` steps, and then the trees and the statistics.

* Trees (docs/algorithm.md, "Cover trees"): every tree has ``1 + 2j`` nodes; node ids follow
  creation order, so the children of a node are two consecutive ids ``left, left + 1`` larger than
  its own, every odd id is the left child of exactly one node, and the root is nobody's child. That
  makes each tree a tree (every node reachable from the root exactly once, no cycle). Depths and
  indices follow ``(D, I) -> (D + 1, 2I - 1), (D + 1, 2I)``; the root's box is the LCBT's action
  box and each child's box is its parent's, halved at the midpoint of axis ``D mod d`` (lower half
  left), bit for bit as the engines compute it.
* Statistics (docs/algorithm.md, "Statistics"): each entry refers to an existing tree, cell and
  node, appears once, has ``1 <= T <= S k`` (a node is visited at most once per step of its block
  per episode: ``S = step_bucket``, 1 by default) and a finite ``Q_hat``; with ``counts="node"``
  every node's count lies in ``[0, S k]``.

Each failure is a ``ValueError`` that names the entry, what was expected and what came.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

__all__ = ["check_lcbt_state", "check_statistics", "check_trees"]

_TREE_KEYS = {
    "tree_sizes": torch.long,
    "tree_depth": torch.long,
    "tree_index": torch.long,
    "tree_left": torch.long,
    "tree_box_low": torch.float64,
    "tree_box_high": torch.float64,
}
_STATS_KEYS = {
    "stats_sizes": torch.long,
    "stats_cell": torch.long,
    "stats_node": torch.long,
    "stats_count": torch.long,
    "stats_mean": torch.float64,
}
_REQUIRED = {"episodes": torch.long, "shape": torch.long, **_TREE_KEYS, **_STATS_KEYS}
_OPTIONAL = {"node_counts": torch.long, "generator_state": torch.uint8, "step_bucket": torch.long}


_INT64_MAX = (1 << 63) - 1


def _fail(key: str, message: str) -> ValueError:
    return ValueError(f"LCBT state entry {key!r}: {message}")


def _as_dict(state: Any) -> dict[str, Any]:
    to_dict = getattr(state, "to_dict", None)
    if not isinstance(state, Mapping) and callable(to_dict):  # a TensorDict
        state = to_dict()
    if not isinstance(state, Mapping):
        raise ValueError(
            f"an LCBT state must be a mapping of tensors (LCBT.state_dict()), got "
            f"{type(state).__name__}"
        )
    return dict(state)


def _tensors(state: dict[str, Any], dtypes: dict[str, torch.dtype]) -> dict[str, torch.Tensor]:
    """The entries of ``dtypes`` as detached CPU tensors, each of exactly its dtype."""
    missing = [key for key in dtypes if key not in state]
    if missing:
        raise _fail(
            missing[0],
            f"missing (the state has no {missing}; expected the keys of LCBT.state_dict())",
        )
    tensors = {}
    for key, dtype in dtypes.items():
        value = state[key]
        if not isinstance(value, torch.Tensor):
            raise _fail(key, f"expected a tensor, got {type(value).__name__}")
        if value.dtype != dtype:
            raise _fail(key, f"expected dtype {dtype}, got {value.dtype}")
        tensors[key] = value.detach().cpu()
    return tensors


def _shape(tensors: dict[str, torch.Tensor], key: str, shape: tuple[int, ...]) -> torch.Tensor:
    value = tensors[key]
    if tuple(value.shape) != shape:
        raise _fail(key, f"expected shape {shape}, got {tuple(value.shape)}")
    return value


def _first(mask: torch.Tensor) -> int:
    return int(mask.nonzero()[0, 0])


def _sizes(tensors, key: str, horizon: int, column: str, wrong, what: str) -> torch.Tensor:
    """The per-tree counts ``tensors[key]``: ``horizon`` of them, none ``wrong``, none larger than
    the entries of ``column`` (so that their sum cannot overflow into a matching length)."""
    sizes = _shape(tensors, key, (horizon,))
    total = tensors[column].shape[0] if tensors[column].ndim == 1 else 0
    bad = wrong(sizes) | (sizes > total)
    if bool(bad.any()):
        step = _first(bad)
        raise _fail(
            key,
            f"tree {step} has {int(sizes[step])} {what}, and at most the {total} entries of "
            f"{column}",
        )
    return sizes


def check_trees(
    state: Mapping[str, Any], horizon: int, low: torch.Tensor, high: torch.Tensor
) -> dict[str, torch.Tensor]:
    """The ``tree_*`` entries of ``state``, checked to be ``horizon`` cover trees over ``[low, high]``.

    Returns them as CPU tensors; raises ``ValueError`` naming the first entry that is not what an
    engine writes.

    Examples:
        >>> import torch
        >>> from torchrl_lcbt.algorithm.cover_tree import CoverTrees
        >>> low, high = torch.tensor([-1.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64)
        >>> state = CoverTrees(low, high, horizon=2).state_dict()
        >>> sorted(check_trees(state, 2, low, high)) == sorted(state)
        True
        >>> state["tree_left"][0] = 0  # the root as its own child: a cycle
        >>> check_trees(state, 2, low, high)
        Traceback (most recent call last):
        ...
        ValueError: LCBT state entry 'tree_left': node 0 of tree 0 has left child 0; children have larger ids than their parent (ids follow creation order)
    """
    state = _as_dict(state)
    tensors = _tensors(state, _TREE_KEYS)
    sizes = _sizes(
        tensors,
        "tree_sizes",
        horizon,
        "tree_depth",
        lambda sizes: (sizes < 3) | (sizes % 2 == 0),
        "nodes; a tree has 1 + 2j >= 3 nodes (the root and pairs of children)",
    )
    nodes = int(sizes.sum())
    dim = low.shape[0]
    for key in ("tree_depth", "tree_index", "tree_left"):
        _shape(tensors, key, (nodes,))
    box_low = _shape(tensors, "tree_box_low", (nodes, dim))
    box_high = _shape(tensors, "tree_box_high", (nodes, dim))
    depth, index, left = tensors["tree_depth"], tensors["tree_index"], tensors["tree_left"]
    starts = torch.cumsum(sizes, 0) - sizes
    tree = torch.repeat_interleave(torch.arange(horizon), sizes)
    local = torch.arange(nodes) - starts[tree]
    size = sizes[tree]

    def where(position: int) -> str:
        return f"node {int(local[position])} of tree {int(tree[position])}"

    internal = left >= 0
    bad = ~internal & (left != -1)
    bad |= internal & ((left <= local) | (left > size - 2))
    if bool(bad.any()):
        position = _first(bad)
        raise _fail(
            "tree_left",
            f"{where(position)} has left child {int(left[position])}; children have larger ids "
            "than their parent (ids follow creation order)"
            if int(left[position]) >= 0
            else f"{where(position)} has left child {int(left[position])}; expected -1 (a leaf) "
            "or the id of a node of that tree",
        )
    bad = internal & (left % 2 == 0)
    if bool(bad.any()):
        position = _first(bad)
        raise _fail(
            "tree_left",
            f"{where(position)} has left child {int(left[position])}; children come in pairs "
            "(left, left + 1) after the root, so a left child's id is odd",
        )
    parent = internal.nonzero().squeeze(-1)
    child = starts[tree[parent]] + left[parent]
    hits = torch.bincount(child, minlength=nodes)
    expected = (local % 2 == 1).long()  # every odd id is a left child, exactly once
    bad = hits != expected
    if bool(bad.any()):
        position = _first(bad)
        lost = int(hits[position]) < int(expected[position])
        raise _fail(
            "tree_left",
            f"{where(position)} is "
            + (
                "nobody's left child: it is not reachable from the root"
                if lost
                else f"the left child of {int(hits[position])} nodes; every node has one parent"
            ),
        )
    roots = starts
    for key, value, root_value in (("tree_depth", depth, 0), ("tree_index", index, 1)):
        bad = value[roots] != root_value
        if bool(bad.any()):
            step = _first(bad)
            raise _fail(
                key, f"the root of tree {step} has {int(value[roots[step]])}, expected {root_value}"
            )
    pairs = (("tree_depth", depth[parent] + 1, depth[parent] + 1),)
    pairs += (("tree_index", 2 * index[parent] - 1, 2 * index[parent]),)
    for key, want_left, want_right in pairs:
        value = tensors[key]
        for offset, want in ((0, want_left), (1, want_right)):
            bad = value[child + offset] != want
            if bool(bad.any()):
                position = int(child[_first(bad)]) + offset
                raise _fail(
                    key,
                    f"{where(position)} has {int(value[position])}, expected {int(want[_first(bad)])} "
                    "from its parent ((D, I) -> (D + 1, 2I - 1), (D + 1, 2I))",
                )
    low, high = low.double().cpu(), high.double().cpu()
    for key, value, corner in (("tree_box_low", box_low, low), ("tree_box_high", box_high, high)):
        bad = (value[roots] != corner).any(-1)
        if bool(bad.any()):
            step = _first(bad)
            raise _fail(
                key,
                f"the root of tree {step} covers {value[roots[step]].tolist()}, this LCBT's action "
                f"box has {corner.tolist()} (a state over another action box is refused)",
            )
    axis = (depth[parent] % dim).unsqueeze(-1)
    middle = (box_low[parent].gather(1, axis) + box_high[parent].gather(1, axis)) / 2
    left_high = box_high[parent].scatter(1, axis, middle)
    right_low = box_low[parent].scatter(1, axis, middle)
    for key, value, offset, want in (
        ("tree_box_low", box_low, 0, box_low[parent]),
        ("tree_box_high", box_high, 0, left_high),
        ("tree_box_low", box_low, 1, right_low),
        ("tree_box_high", box_high, 1, box_high[parent]),
    ):
        bad = (value[child + offset] != want).any(-1)
        if bool(bad.any()):
            row = _first(bad)
            position = int(child[row]) + offset
            raise _fail(
                key,
                f"{where(position)} has {value[position].tolist()}, expected {want[row].tolist()}: "
                "its parent's box halved at the midpoint of axis D mod d (lower half left)",
            )
    return tensors


def check_statistics(
    state: Mapping[str, Any],
    horizon: int,
    tree_sizes: torch.Tensor | None = None,
    num_cells: int | None = None,
    episodes: int | None = None,
    step_bucket: int = 1,
) -> dict[str, torch.Tensor]:
    """The ``stats_*`` entries of ``state``, checked against trees of ``tree_sizes`` nodes.

    ``horizon`` is the number of trees. ``tree_sizes``, ``num_cells`` and ``episodes`` (``k``)
    bound the nodes, cells and counts where given (``None``: only ``node >= 0``, ``cell >= 0`` and
    ``T >= 1``); with ``step_bucket = S`` a tree serves ``S`` steps, so ``T <= S k``.

    Examples:
        >>> import torch
        >>> from torchrl_lcbt.algorithm.statistics import SparseStatistics
        >>> stats = SparseStatistics(horizon=1)
        >>> stats.set(0, cell=3, node=1, count=2, mean=0.5)
        >>> state = stats.state_dict()
        >>> _ = check_statistics(state, 1, torch.tensor([3]), num_cells=4, episodes=2)
        >>> check_statistics(state, 1, torch.tensor([3]), num_cells=4, episodes=1)
        Traceback (most recent call last):
        ...
        ValueError: LCBT state entry 'stats_count': entry 0 (tree 0, cell 3, node 1) has T = 2, expected 1 <= T <= k = 1 (a node is visited at most once per episode)
    """
    state = _as_dict(state)
    tensors = _tensors(state, _STATS_KEYS)
    sizes = _sizes(
        tensors, "stats_sizes", horizon, "stats_cell", lambda sizes: sizes < 0, "entries (>= 0)"
    )
    entries = int(sizes.sum())
    for key in ("stats_cell", "stats_node", "stats_count", "stats_mean"):
        _shape(tensors, key, (entries,))
    cell, node = tensors["stats_cell"], tensors["stats_node"]
    count, mean = tensors["stats_count"], tensors["stats_mean"]
    step = torch.repeat_interleave(torch.arange(horizon), sizes)

    def where(position: int) -> str:
        return (
            f"entry {position} (tree {int(step[position])}, cell {int(cell[position])}, "
            f"node {int(node[position])})"
        )

    cells = "" if num_cells is None else f", {num_cells})"
    nodes_bound = torch.full_like(node, 1 << 31) if tree_sizes is None else tree_sizes[step]
    # Clamped to int64: a corrupted k near 2**63 must give a refusal, not an overflow.
    most = (1 << 62) if episodes is None else min(episodes * step_bucket, _INT64_MAX)
    per_episode = (
        "a node is visited at most once per episode"
        if step_bucket == 1
        else f"a node is visited at most once per step of its block of {step_bucket} per episode"
    )
    checks = (
        (
            "stats_cell",
            (cell < 0) | (cell >= (num_cells if num_cells is not None else 1 << 62)),
            f"expected a cell in [0{cells or ', M)'}",
        ),
        (
            "stats_node",
            (node < 0) | (node >= nodes_bound),
            "expected a node of its tree (in [0, tree_sizes[tree]))",
        ),
        (
            "stats_count",
            (count < 1) | (count > most),
            (
                f"expected 1 <= T <= k = {episodes} ({per_episode})"
                if step_bucket == 1
                else f"expected 1 <= T <= step_bucket * k = {most} ({per_episode})"
            )
            if episodes is not None
            else "expected T >= 1 (an entry is stored at its first visit)",
        ),
        ("stats_mean", ~torch.isfinite(mean), "expected a finite Q_hat"),
    )
    for key, bad, expected in checks:
        if bool(bad.any()):
            position = _first(bad)
            value = tensors[key][position].item()
            name = {"stats_count": "T", "stats_mean": "Q_hat"}.get(key, key[len("stats_") :])
            raise _fail(key, f"{where(position)} has {name} = {value}, {expected}")
    if entries:
        _, inverse, counts = torch.unique(
            torch.stack([step, cell, node], dim=1), dim=0, return_inverse=True, return_counts=True
        )
        bad = counts[inverse] > 1
        if bool(bad.any()):
            raise _fail(
                "stats_node",
                f"{where(_first(bad))} appears more than once; each (tree, cell, node) has one entry",
            )
    return tensors


def check_lcbt_state(lcbt: Any, state: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """``state`` checked to be a state of ``lcbt`` (an :class:`~torchrl_lcbt.LCBT` of either engine).

    Reads only ``lcbt``'s configuration (horizon, cells, action box, ``counts``, ``step_bucket``,
    generator), so it may
    run on another thread than the one using ``lcbt``. Returns the entries as CPU tensors, ready to
    install; raises ``ValueError`` naming the first entry that is wrong.

    Examples:
        >>> import torch
        >>> from torchrl_lcbt import LCBT
        >>> lcbt = LCBT(low=[-1.0], high=[1.0], horizon=2, num_cells=4, cell_diameter=0.0)
        >>> other = LCBT(low=[-2.0], high=[2.0], horizon=2, num_cells=4, cell_diameter=0.0)
        >>> check_lcbt_state(lcbt, other.state_dict())
        Traceback (most recent call last):
        ...
        ValueError: LCBT state entry 'tree_box_low': the root of tree 0 covers [-2.0], this LCBT's action box has [-1.0] (a state over another action box is refused)
    """
    state = _as_dict(state)
    node_counts = getattr(lcbt, "counts", "cell") == "node"
    missing = [key for key in _REQUIRED if key not in state]
    if missing:
        raise _fail(
            missing[0],
            f"missing: this is not an LCBT state (LCBT.state_dict()); it has no {missing} "
            f"(keys: {sorted(map(str, state))})",
        )
    allowed = {*_REQUIRED, *_OPTIONAL}
    unknown = sorted(str(key) for key in state if key not in allowed)
    if unknown:
        raise _fail(
            unknown[0], f"unknown (expected only the keys of LCBT.state_dict(), got {unknown})"
        )
    if ("node_counts" in state) != node_counts:
        raise _fail(
            "node_counts",
            f"the state is from an LCBT with counts={'node' if 'node_counts' in state else 'cell'}, "
            f"this one has counts={lcbt.counts!r}",
        )
    head = _tensors(state, {"episodes": torch.long, "shape": torch.long})
    episodes = int(_shape(head, "episodes", ()))
    if episodes < 0:
        raise _fail("episodes", f"expected k >= 0, got {episodes}")
    expected = [lcbt.horizon, lcbt.num_cells, lcbt.dim]
    shape = _shape(head, "shape", (3,)).tolist()
    if shape != expected:
        raise _fail(
            "shape",
            f"the state is for (horizon, num_cells, action dim) = {shape}, this LCBT has {expected}",
        )
    bucket = lcbt.step_bucket
    if "step_bucket" in state:
        saved = _tensors(state, {"step_bucket": torch.long})
        saved_bucket = int(_shape(saved, "step_bucket", ()))
        head.update(saved)
    else:
        saved_bucket = 1  # a state saved before the option existed: one tree per step
    if saved_bucket != bucket:
        raise _fail(
            "step_bucket",
            f"the state is from an LCBT with step_bucket={saved_bucket}"
            + ("" if "step_bucket" in state else " (it has no step_bucket entry)")
            + f", this one has step_bucket={bucket} (steps per tree)",
        )
    trees = lcbt.num_trees
    tree_sizes = state.get("tree_sizes")
    if isinstance(tree_sizes, torch.Tensor) and tree_sizes.ndim == 1:
        if tree_sizes.shape[0] != trees:
            raise _fail(
                "tree_sizes",
                f"the state has {tree_sizes.shape[0]} trees, this LCBT has {trees} "
                f"(ceil(horizon / step_bucket) = ceil({lcbt.horizon} / {bucket}))",
            )
    tensors = {**head, **check_trees(state, trees, lcbt.low, lcbt.high)}
    tensors.update(
        check_statistics(state, trees, tensors["tree_sizes"], lcbt.num_cells, episodes, bucket)
    )
    if node_counts:
        counts = _tensors(state, {"node_counts": torch.long})
        counts = _shape(counts, "node_counts", (int(tensors["tree_sizes"].sum()),))
        bad = (counts < 0) | (counts > min(episodes * bucket, _INT64_MAX))
        if bool(bad.any()):
            position = _first(bad)
            most = f"k = {episodes}" if bucket == 1 else f"step_bucket * k = {episodes * bucket}"
            raise _fail(
                "node_counts",
                f"node {position} (in tree order) has T = {int(counts[position])}, expected "
                f"0 <= T <= {most}",
            )
        tensors["node_counts"] = counts
    if "generator_state" in state:
        generator_state = _tensors(state, {"generator_state": torch.uint8})["generator_state"]
        generator = getattr(lcbt, "generator", None)
        if generator is not None:
            try:
                torch.Generator(device=generator.device).set_state(generator_state)
            except (RuntimeError, TypeError, ValueError) as error:
                raise _fail(
                    "generator_state", f"not a state of a {generator.device} generator ({error})"
                ) from None
        tensors["generator_state"] = generator_state
    return tensors
