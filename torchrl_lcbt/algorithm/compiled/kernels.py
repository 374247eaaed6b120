"""Compiled (numba) kernels of :class:`~torchrl_lcbt.algorithm.compiled.CompiledLCBT`.

The same arithmetic, in the same order, as the Python engine of :class:`~torchrl_lcbt.LCBT`
(``_log_root``, ``_lower``, ``closure_upper``, ``walk_exact``, ``_check_lists`` and ``_apply``), on
flat arrays instead of lists and dicts, so that both engines take the same decisions bit for bit
(``tests/test_lcbt_paths.py``, ``tests/test_compiled_lcbt.py``). No ``fastmath``: IEEE evaluation
in source order.

Layout (``H`` trees sharing a node capacity ``C``; ``S`` statistics slots; a hash table of ``2^p``):

- ``tree [4, H, C]`` int64: ``LEFT`` (left child id, -1 at a leaf; the right child is ``left + 1``),
  ``DEPTH``, ``PARENT``, ``INDEX`` (the ``I`` of ``(D, I)``); ``boxes [3, H, C, d]`` float64: ``LOW``,
  ``HIGH``, ``CENTER``; ``meta [3, H]`` int64: ``SIZE``, ``LEFTMOST`` (the leaf reached by always
  going left), ``MAX_DEPTH``.
- ``slots [S, 4]`` int64, one row per visited ``(step, cell, node)`` (a row shares a cache line):
  ``NEXT`` (the pair's next slot, -1 at the end), ``NODE``, ``PAIR`` (``step * M + cell``), ``COUNT``
  (``T``); ``mean [S]`` float64 (``Q_hat``).
- ``table [2^p, 2]`` int64: the (key, value) rows of an open-addressing hash table (linear probing,
  at most half full) from ``(pair << 32) | node`` to the slot, and from ``(pair << 32) | HEAD`` to the first
  slot of the pair's list, so that memory follows the visited pairs, not ``H * M``.
- ``counters [5]`` int64: ``k``, the total node count, slots used, table entries used, and the stamp
  that numbers the walks (``scratch_int [3, C]``: ``OWN_STAMP``, ``CLOSURE_STAMP``, ``ORDER``;
  ``scratch_float [2, C]``: ``OWN_VALUE``, ``UPPER``; valid where the stamp matches).

Kernels never allocate state: :func:`apply_episodes` stops before an episode that might not fit
and returns its index; the caller grows the arrays and calls again from there.
Arguments are few and packed: a kernel call costs about 0.1 us per argument to dispatch.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

# Explicit signatures on the entry points: each is compiled (or loaded from numba's on-disk cache)
# when this module is imported, never in the middle of a run, and inputs of another type are
# rejected rather than compiled for. The helpers they call are compiled into them (no signature:
# a cached entry point never compiles them again). State arrays are C-contiguous; inputs may be
# any layout.
_i64, _f64 = types.int64, types.float64
_in1 = types.Array(types.int64, 1, "A")
_in2 = types.Array(types.int64, 2, "A")
_f2 = types.Array(types.float64, 2, "A")
_b2 = types.Array(types.boolean, 2, "A")
_c1 = types.Array(types.int64, 1, "C")
_c2 = types.Array(types.int64, 2, "C")
_c3 = types.Array(types.int64, 3, "C")
_d1 = types.Array(types.float64, 1, "C")
_d2 = types.Array(types.float64, 2, "C")
_d4 = types.Array(types.float64, 4, "C")
_OPTIONS = dict(cache=True, nogil=True)
# sizes, tree, boxes, meta, table, slots, mean: the state every entry point reads.
_STATE = (_d1, _c3, _d4, _c2, _c2, _c2, _d1)

NEG_INF = -math.inf
EMPTY = -1
# Queries whose state is read ahead in one block (``_touch_lists``): their lines stay in the
# core's caches until the block is walked.
PREFETCH = 256
# Depths for which nu1 * rho**D is tabulated up front (``sizes``; grown when a tree gets near).
SIZE_TERMS = 256
HEAD = (1 << 32) - 1  # the node field of a pair's list-head key (node ids stay below it)
LEFT, DEPTH, PARENT, INDEX = 0, 1, 2, 3
LOW, HIGH, CENTER = 0, 1, 2
SIZE, LEFTMOST, MAX_DEPTH = 0, 1, 2
NEXT, NODE, PAIR, COUNT = 0, 1, 2, 3
EPISODES, NODES, SLOTS, ENTRIES, STAMP = 0, 1, 2, 3, 4
OWN_STAMP, CLOSURE_STAMP, ORDER = 0, 1, 2
OWN_VALUE, UPPER = 0, 1


@njit(**_OPTIONS)
def _hash(key, mask):
    # The splitmix64 finaliser: every key bit moves the high bits used as the position. The
    # position is the top bits (the top 32 times the table size, shifted back): doubling the
    # table sends position i to 2i or 2i + 1, so that a rehash, which reads the old table in
    # order, writes the new one almost in order too (not at random: a cache miss per entry).
    x = np.uint64(key)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    x = x ^ (x >> np.uint64(31))
    return np.int64(((x >> np.uint64(32)) * np.uint64(mask + 1)) >> np.uint64(32))


@njit(**_OPTIONS)
def _probe(table, key):
    """The position holding ``key``, or the empty position where it would go."""
    mask = table.shape[0] - 1
    position = _hash(key, mask)
    while True:
        found = table[position, 0]
        if found == key or found == EMPTY:
            return position
        position = (position + 1) & mask


@njit(**_OPTIONS)
def find(table, key):
    """The value stored under ``key``, or -1."""
    position = _probe(table, key)
    return table[position, 1] if table[position, 0] == key else -1


@njit(**_OPTIONS)
def store(table, key, value):
    """Sets ``key -> value``; returns 1 if the key is new, else 0."""
    position = _probe(table, key)
    new = 1 if table[position, 0] == EMPTY else 0
    table[position, 0] = key
    table[position, 1] = value
    return new


@njit(types.void(_c2, _c2), **_OPTIONS)
def rehash(old, table):
    """Inserts every entry of ``old`` into the (empty, larger) ``table``."""
    for position in range(old.shape[0]):
        if old[position, 0] != EMPTY:
            store(table, old[position, 0], old[position, 1])


@njit(**_OPTIONS)
def log_root(counters, num_cells, delta):
    """``u = sqrt(ln(2 M k sum|T| / delta))`` with ``k >= 1`` (LCBT._log_root)."""
    k = counters[EPISODES] if counters[EPISODES] > 1 else 1
    return math.sqrt(math.log(2 * num_cells * k * counters[NODES] / delta))


@njit(**_OPTIONS)
def _sort_small(values):
    """Sorts ``values`` in place by insertion: a closure holds a few distinct node ids (a tree's
    depth per visited node), where numba's general sort costs more than the walk around it."""
    for position in range(1, values.shape[0]):
        value = values[position]
        before = position - 1
        while before >= 0 and values[before] > value:
            values[before + 1] = values[before]
            before -= 1
        values[before + 1] = value


@njit(**_OPTIONS)
def _touch_lists(steps, cells, start, stop, num_cells, table, slots, mean):
    """Reads the hash-table rows, slots and means that walking queries ``start:stop`` will read.

    Only a prefetch: the walks of a batch read state spread over megabytes (one cache miss per
    table row, slot and mean), and a walk's reads depend on each other, so walking them cold
    waits on each miss in turn. This loop's reads for different queries are independent and the
    processor overlaps them; the walks that follow find the lines in cache. Returns a sum of what
    it read, so that the reads are not optimised away.
    """
    total = 0.0
    for query in range(start, stop):
        slot = find(table, ((steps[query] * num_cells + cells[query]) << 32) | HEAD)
        while slot >= 0:
            total += mean[slot]
            slot = slots[slot, NEXT]
    return total


@njit(**_OPTIONS)
def _walk(step, cell, root, horizon, num_cells, state_term, sizes, tree, meta, table, slots, mean,
          scratch_int, scratch_float, stamp):  # fmt: skip
    """WorTraverse of one (step, cell): exact ``B`` over the visited closure, then the walk."""
    slot = find(table, ((step * num_cells + cell) << 32) | HEAD)
    if slot < 0:
        return meta[LEFTMOST, step]  # no statistics: every B is -inf, the walk goes left
    scale = (horizon - step) * root
    left, depth, parent = tree[LEFT, step], tree[DEPTH, step], tree[PARENT, step]
    own_stamp, closure_stamp, order = (
        scratch_int[OWN_STAMP],
        scratch_int[CLOSURE_STAMP],
        scratch_int[ORDER],
    )
    own_value, upper = scratch_float[OWN_VALUE], scratch_float[UPPER]
    members = 0
    while slot >= 0:
        node = slots[slot, NODE]
        visits = slots[slot, COUNT]
        if visits > 0:
            # LCBT._lower: Q_hat - (H - t) u / sqrt(2T) - L_s d_s - nu1 rho^D, in that order.
            value = mean[slot] - scale / math.sqrt(2.0 * visits) - state_term - sizes[depth[node]]
        else:
            value = NEG_INF
        own_stamp[node] = stamp
        own_value[node] = value
        while node >= 0 and closure_stamp[node] != stamp:
            closure_stamp[node] = stamp
            order[members] = node
            members += 1
            node = parent[node]
        slot = slots[slot, NEXT]
    closure = order[:members]
    _sort_small(closure)
    # closure_upper: children (larger ids) before their parents; Python's min and max.
    for position in range(members - 1, -1, -1):
        node = closure[position]
        own = own_value[node] if own_stamp[node] == stamp else NEG_INF
        child = left[node]
        if child < 0:
            upper[node] = own
        else:
            b_left = upper[child] if closure_stamp[child] == stamp else NEG_INF
            b_right = upper[child + 1] if closure_stamp[child + 1] == stamp else NEG_INF
            below = b_right if b_right < b_left else b_left
            upper[node] = below if below > own else own
    # walk_exact: left on ties.
    node = 0
    while left[node] >= 0:
        child = left[node]
        b_left = upper[child] if closure_stamp[child] == stamp else NEG_INF
        b_right = upper[child + 1] if closure_stamp[child + 1] == stamp else NEG_INF
        node = child + 1 if b_left > b_right else child
    return node


@njit(
    [
        _i64(
            _in1,
            _in1,
            _c1,
            types.Array(dtype, 2, "C"),
            _i64,
            _i64,
            _f64,
            _f64,
            *_STATE,
            _c2,
            _d2,
            _c1,
        )
        for dtype in (types.float32, types.float64)
    ],
    **_OPTIONS,
)
def select(steps, cells, nodes, actions, horizon, num_cells, delta, state_term, sizes, tree, boxes,
           meta, table, slots, mean, scratch_int, scratch_float, counters):  # fmt: skip
    """WorTraverse for every query, each distinct (step, cell) walked once per call.

    Writes the nodes, and their boxes' centres into ``actions`` when it has a row per query (the
    cast to its dtype is numpy's). Returns the first query out of range (nothing is selected), or -1.
    """
    queries = steps.shape[0]
    for query in range(queries):
        if not (0 <= steps[query] < horizon and 0 <= cells[query] < num_cells):
            return query
    root = log_root(counters, num_cells, delta)
    capacity = 1
    while capacity < 2 * queries:
        capacity *= 2
    memo = np.full((capacity if queries > 1 else 1, 2), EMPTY, dtype=np.int64)
    warm = 0.0
    for query in range(queries):
        if queries > 1 and query % PREFETCH == 0:
            warm += _touch_lists(steps, cells, query, min(query + PREFETCH, queries), num_cells,
                                 table, slots, mean)  # fmt: skip
        step, cell = steps[query], cells[query]
        pair = step * num_cells + cell
        node = find(memo, pair) if queries > 1 else -1
        if node < 0:
            counters[STAMP] += 1
            node = _walk(step, cell, root, horizon, num_cells, state_term, sizes, tree, meta,
                         table, slots, mean, scratch_int, scratch_float, counters[STAMP])  # fmt: skip
            if queries > 1:
                store(memo, pair, node)
        nodes[query] = node
    # Kept where nothing reads it (a walk's values are valid under its own stamp only), so that
    # the prefetch's reads are not removed as dead code.
    scratch_float[OWN_VALUE, 0] = warm
    if actions.shape[0] == queries:
        for query in range(queries):
            for axis in range(actions.shape[1]):
                actions[query, axis] = boxes[CENTER, steps[query], nodes[query], axis]
    return -1


@njit(**_OPTIONS)
def _check(rows, lengths, cells, nodes, rewards, attacked, horizon, num_cells, meta):
    """Index in ``rows`` of the first episode LCBT._check_lists would reject, or -1."""
    for position in range(rows.shape[0]):
        row, length = rows[position], lengths[position]
        if not 1 <= length <= horizon:
            return position
        total = 0.0
        for step in range(length):
            reward = rewards[row, step]
            total += abs(reward)
            if total - total != 0.0:  # NaN or inf, of a reward or of the sum (LCBT._check_lists)
                return position
            if not 0 <= cells[row, step] < num_cells:
                return position
            if attacked[row, step] and not 0 <= nodes[row, step] < meta[SIZE, step]:
                return position
    return -1


@njit(**_OPTIONS)
def _has_room(horizon, sizes, tree, meta, table, slots, counters):
    """Whether one more episode fits: one expansion and one slot (two table entries) per step."""
    if np.max(meta[SIZE]) + 2 > tree.shape[2]:
        return False
    if counters[SLOTS] + horizon > slots.shape[0]:
        return False
    if 2 * (counters[ENTRIES] + 2 * horizon) > table.shape[0]:
        return False
    return np.max(meta[MAX_DEPTH]) + 2 < sizes.shape[0]


@njit(types.void(_i64, _i64, _c3, _d4, _c2), **_OPTIONS)
def expand(step, node, tree, boxes, meta):
    """CoverTrees.expand: two children splitting the node's box at the midpoint of axis D mod d."""
    first = meta[SIZE, step]
    node_depth = tree[DEPTH, step, node]
    dim = boxes.shape[3]
    split = node_depth % dim
    middle = (boxes[LOW, step, node, split] + boxes[HIGH, step, node, split]) / 2
    for offset in range(2):
        child = first + offset
        tree[LEFT, step, child] = -1
        tree[DEPTH, step, child] = node_depth + 1
        tree[PARENT, step, child] = node
        tree[INDEX, step, child] = 2 * tree[INDEX, step, node] - 1 + offset
        for axis in range(dim):
            boxes[LOW, step, child, axis] = boxes[LOW, step, node, axis]
            boxes[HIGH, step, child, axis] = boxes[HIGH, step, node, axis]
    boxes[HIGH, step, first, split] = middle
    boxes[LOW, step, first + 1, split] = middle
    for offset in range(2):
        for axis in range(dim):
            low = boxes[LOW, step, first + offset, axis]
            boxes[CENTER, step, first + offset, axis] = (
                low + boxes[HIGH, step, first + offset, axis]
            ) / 2
    tree[LEFT, step, node] = first
    if meta[LEFTMOST, step] == node:
        meta[LEFTMOST, step] = first
    meta[SIZE, step] = first + 2
    if node_depth + 1 > meta[MAX_DEPTH, step]:
        meta[MAX_DEPTH, step] = node_depth + 1


@njit(_i64(_in1, _in1, _in2, _in2, _f2, _b2, _i64, _i64, _c2), **_OPTIONS)
def check_episodes(rows, lengths, cells, nodes, rewards, attacked, horizon, num_cells, meta):
    """Index in ``rows`` of the first episode LCBT._check_lists would reject, or -1."""
    return _check(rows, lengths, cells, nodes, rewards, attacked, horizon, num_cells, meta)


@njit(_i64(_i64, _in1, _in1, _in2, _in2, _f2, _b2, _i64, _i64, _f64, *_STATE, _c1), **_OPTIONS)
def apply_episodes(start, rows, lengths, cells, nodes, rewards, attacked, horizon, num_cells,
                   delta, sizes, tree, boxes, meta, table, slots, mean, counters):  # fmt: skip
    """LCBT._apply for the (checked) episodes ``rows[start:]``, in that order.

    Episode ``i`` is the first ``lengths[i]`` steps of row ``rows[i]``. Stops before an episode
    that might not fit the capacities (:func:`_has_room`) and returns its index, so that the
    caller grows the arrays (by doubling: amortised O(1) per entry) and goes on from there;
    returns ``rows.shape[0]`` once all are applied.
    """
    for position in range(start, rows.shape[0]):
        if not _has_room(horizon, sizes, tree, meta, table, slots, counters):
            return position
        row, length = rows[position], lengths[position]
        counters[EPISODES] += 1
        root = log_root(counters, num_cells, delta)
        continuation = 0.0  # G: sum of the rewards after step h
        weight = 1.0  # rho_IS: product of the importance weights after step h
        for step in range(length - 1, -1, -1):
            reward = rewards[row, step]
            hit = attacked[row, step]
            if hit:
                node = nodes[row, step]
                value = reward + continuation * weight
                pair = step * num_cells + cells[row, step]
                slot = find(table, (pair << 32) | node)
                if slot < 0:
                    visits = 1
                    slot = counters[SLOTS]
                    counters[SLOTS] += 1
                    slots[slot, NODE] = node
                    slots[slot, PAIR] = pair
                    slots[slot, COUNT] = 1
                    mean[slot] = (1 - 1 / 1) * 0.0 + value / 1
                    slots[slot, NEXT] = find(table, (pair << 32) | HEAD)
                    counters[ENTRIES] += store(table, (pair << 32) | HEAD, slot)
                    counters[ENTRIES] += store(table, (pair << 32) | node, slot)
                else:
                    visits = slots[slot, COUNT] + 1
                    mean[slot] = (1 - 1 / visits) * mean[slot] + value / visits
                    slots[slot, COUNT] = visits
                # Expansion rule, with this episode's k and the current node count.
                if tree[LEFT, step, node] < 0:
                    radius = (horizon - step) * root / math.sqrt(2.0 * visits)
                    if sizes[tree[DEPTH, step, node]] >= radius:
                        expand(step, node, tree, boxes, meta)
                        counters[NODES] += 2
                        root = log_root(counters, num_cells, delta)
            # Correction 1: G and rho_IS advance at every step, attacked or not.
            continuation = reward + continuation
            weight = (0.0 if hit else 1.0) * weight
    return rows.shape[0]


@njit(_i64(_c1, _c1, _c1, _d1, _c2, _c2, _d1), **_OPTIONS)
def load_slots(pairs, nodes, counts, means, table, slots, mean):
    """Loads statistics entries, in order, into empty arrays; returns the table entries used."""
    entries = 0
    for slot in range(pairs.shape[0]):
        pair = pairs[slot]
        slots[slot, NODE] = nodes[slot]
        slots[slot, PAIR] = pair
        slots[slot, COUNT] = counts[slot]
        mean[slot] = means[slot]
        slots[slot, NEXT] = find(table, (pair << 32) | HEAD)
        entries += store(table, (pair << 32) | HEAD, slot)
        entries += store(table, (pair << 32) | nodes[slot], slot)
    return entries
