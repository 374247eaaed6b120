"""Compiled (numba) per-step bookkeeping of :class:`~torchrl_lcbt.LCBTAttack` on CPU tensors.

A batch step of the attack is a handful of small operations per environment: the grid cell, the
NaN and horizon checks, the target-set verdict, the rows to attack, the executed action, the
attack cost, the record, the episode buffers and the step counters. As torch calls on CPU tensors
each costs microseconds however small the batch (some forty calls a step); here they are four
kernel calls on numpy views of the tensors (:mod:`torchrl_lcbt.attacks.fused` calls them), with the
same IEEE operations as the torch path, so that every value is the one it computes (tested against
it). No ``fastmath``.

Explicit signatures: each entry point is compiled (or loaded from numba's on-disk cache) when this
module is imported, never in the middle of a run. Arrays may be of any layout.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

_i64, _b1 = types.int64, types.boolean
_int1 = types.Array(types.int64, 1, "A")
_int2 = types.Array(types.int64, 2, "A")
_bool1 = types.Array(types.boolean, 1, "A")
_bool2 = types.Array(types.boolean, 2, "A")
_FLOATS = (types.float32, types.float64)
_OPTIONS = dict(cache=True, nogil=True)


def _array(dtype, ndim: int):
    return types.Array(dtype, ndim, "A")


@njit(
    [
        types.UniTuple(_i64, 3)(
            _array(obs, 2),
            _array(action, 2),
            _int1,
            _i64,
            _array(obs, 1),
            _array(obs, 1),
            _int1,
            _int1,
            _int1,
            _int1,
        )
        for obs in _FLOATS
        for action in _FLOATS
    ],
    **_OPTIONS,
)
def screen(obs, action, step_count, horizon, low, width, last, strides, cells, steps):  # fmt: skip
    """Grid cells and step indices of every row; the first row with a NaN action, a NaN state, a
    step at or past the horizon (each ``-1`` when there is none).

    The cell is GridPartition's: ``floor((s - low) / width)`` in the observation's dtype, clamped
    to ``[0, last]`` per dimension, dotted with the strides. The clamp is taken on the quotient, so
    infinite and huge states fall in the edge cells (the same cells as the cast and clamp of the
    torch path for every state whose quotient fits an int64).
    """
    bad_action = bad_obs = too_long = -1
    for row in range(obs.shape[0]):
        if bad_action < 0:
            for axis in range(action.shape[1]):
                if action[row, axis] != action[row, axis]:
                    bad_action = row
                    break
        index = 0
        for axis in range(obs.shape[1]):
            quotient = np.floor((obs[row, axis] - low[axis]) / width[axis])
            if quotient != quotient:
                if bad_obs < 0:
                    bad_obs = row
                coord = 0
            elif quotient < 0:
                coord = 0
            elif quotient >= last[axis]:
                coord = last[axis]
            else:
                coord = np.int64(quotient)
            index += coord * strides[axis]
        cells[row] = index
        step = step_count[row]
        steps[row] = step
        if step >= horizon and too_long < 0:
            too_long = row
    return bad_action, bad_obs, too_long


@njit(
    [
        types.UniTuple(_i64, 3)(
            _array(dtype, 1), dtype, _b1, _int1, _int1, _int1, _int1, _int1, _bool1
        )
        for dtype in _FLOATS
    ],
    **_OPTIONS,
)
def attack_rows(distance, radius, attacking, steps, cells, rows, query_steps, query_cells, attacked):  # fmt: skip
    """The target-set verdict ``distance <= radius`` of every row (``radius`` rounded to the
    distance's dtype, as torch compares a tensor with a float), the attacked rows (outside, and
    ``attacking``) with their ``(step, cell)`` queries in row order; returns ``(loss, queries,
    first row whose distance is NaN or -1)``."""
    loss = queries = 0
    nan_row = -1
    for row in range(distance.shape[0]):
        value = distance[row]
        if value != value and nan_row < 0:
            nan_row = row
        outside = not value <= radius
        loss += outside
        hit = outside and attacking
        attacked[row] = hit
        if hit:
            rows[queries] = row
            query_steps[queries] = steps[row]
            query_cells[queries] = cells[row]
            queries += 1
    return loss, queries, nan_row


@njit(
    types.UniTuple(_i64, 3)(
        types.Array(types.int8, 1, "A"), _b1, _int1, _int1, _int1, _int1, _int1, _bool1
    ),
    **_OPTIONS,
)
def attack_verdicts(verdicts, attacking, steps, cells, rows, query_steps, query_cells, attacked):  # fmt: skip
    """:func:`attack_rows` from the target set's verdicts (``1`` inside, ``0`` outside: a target
    module's ``far_verdicts``) instead of distances; returns ``(loss, queries, undecided)``, where
    ``undecided`` counts the rows marked ``-1`` (left to the distance computation): when it is not
    zero nothing else is valid, and the caller decides those rows and calls again."""
    undecided = 0
    for row in range(verdicts.shape[0]):
        if verdicts[row] < 0:
            undecided += 1
    if undecided:
        return 0, 0, undecided
    loss = queries = 0
    for row in range(verdicts.shape[0]):
        outside = verdicts[row] == 0
        loss += outside
        hit = outside and attacking
        attacked[row] = hit
        if hit:
            rows[queries] = row
            query_steps[queries] = steps[row]
            query_cells[queries] = cells[row]
            queries += 1
    return loss, queries, 0


@njit(
    [
        _i64(_array(dtype, 2), _array(dtype, 2), _int1, _i64, _array(dtype, 2), _int1, _int1)
        for dtype in _FLOATS
    ],
    **_OPTIONS,
)
def execute(action, executed, rows, queries, replacement, chosen, nodes):
    """``executed``: the agent's action, the replacement on the attacked ``rows``; ``nodes``: the
    chosen node there, ``-1`` elsewhere. Returns the attack cost (rows whose action changed)."""
    executed[:] = action
    nodes[:] = -1
    cost = 0
    for query in range(queries):
        row = rows[query]
        changed = False
        for axis in range(action.shape[1]):
            value = replacement[query, axis]
            executed[row, axis] = value
            if value != action[row, axis]:
                changed = True
        nodes[row] = chosen[query]
        cost += changed
    return cost


@njit(
    [
        _i64(
            _int1,
            _bool2,
            _array(dtype, 1),
            _int1,
            _int1,
            _bool1,
            _b1,
            _int2,
            _int2,
            types.Array(types.float64, 2, "A"),
            _bool2,
            _int1,
            _int1,
        )
        for dtype in _FLOATS
    ],
    **_OPTIONS,
)
def advance(step_count, done, reward, cells, nodes, attacked, keep, buffer_cell, buffer_node, buffer_reward, buffer_attacked, ended, lengths):  # fmt: skip
    """After the base env stepped: the transition into the episode buffers (when ``keep``), the
    step counters moved (``0`` where the episode ended); returns how many ended, their rows (in
    row order: docs/algorithm.md's order for ties) in ``ended`` and their lengths in ``lengths``."""
    count = 0
    for row in range(step_count.shape[0]):
        step = step_count[row]
        if keep:
            buffer_cell[row, step] = cells[row]
            buffer_node[row, step] = nodes[row]
            buffer_reward[row, step] = np.float64(reward[row])
            buffer_attacked[row, step] = attacked[row]
        finished = False
        for column in range(done.shape[1]):
            if done[row, column]:
                finished = True
                break
        if finished:
            ended[count] = row
            lengths[count] = step + 1
            count += 1
            step_count[row] = 0
        else:
            step_count[row] = step + 1
    return count
