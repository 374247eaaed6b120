"""Compiled (numba) elementwise parts of :class:`~torchrl_lcbt.envs.targets.VehicleTargetPolicy`.

The policy runs at every attacked step of a Vehicle env: some thirty torch calls on a batch of
states, each costing microseconds on the CPU however small the batch. Its elementwise arithmetic
is done here in two kernel calls on numpy views (the same IEEE operations in the same order, no
``fastmath``); the reductions (the norms and the sums over coordinates) stay torch calls on the
same values, so that the policy's outputs are the torch computation's bit for bit (tested against
it). Compiled when imported (explicit signatures, numba's on-disk cache).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

_f64 = types.float64
_f64_1 = types.Array(types.float64, 1, "A")
_f64_2 = types.Array(types.float64, 2, "A")
_f64_3 = types.Array(types.float64, 3, "C")
_OPTIONS = dict(cache=True, nogil=True)


@njit(**_OPTIONS)
def _clamp(value, low, high):
    # torch.clamp: NaN stays NaN; the bound replaces a value strictly beyond it.
    if value != value:
        return value
    if value < low:
        return low
    if value > high:
        return high
    return value


@njit(**_OPTIONS)
def _clamp_min(value, low):
    if value != value:
        return value
    return low if value < low else value


@njit(
    [types.void(types.Array(dtype, 2, "A"), _f64, _f64_3) for dtype in (types.float32, _f64)],
    **_OPTIONS,
)
def greedy(observation, center, out):
    """``out[0]``: ``v = s - c`` (in float64); ``out[1]``: the greedy offset ``v - clamp(v, -1, 1)``;
    ``out[2]``: the greedy move ``out[1] - v``."""
    for row in range(observation.shape[0]):
        for axis in range(observation.shape[1]):
            offset = np.float64(observation[row, axis]) - center
            greedy_offset = offset - _clamp(offset, -1.0, 1.0)
            out[0, row, axis] = offset
            out[1, row, axis] = greedy_offset
            out[2, row, axis] = greedy_offset - offset


@njit(types.int64(_f64_1, _f64), **_OPTIONS)
def count_near(greedy_distance, radius):
    """Rows whose greedy point is not ``>= radius`` from the centre (NaN counts)."""
    near = 0
    for row in range(greedy_distance.shape[0]):
        if not greedy_distance[row] >= radius:
            near += 1
    return near


@njit(types.void(_f64_1, _f64_1, _f64_1, _f64_1, _f64, _f64_1), **_OPTIONS)
def discriminant(greedy_distance, distance, move_sq, half_b, radius, out):
    """``clamp_min(half_b^2 - clamp_min(move_sq, 1e-24) (distance^2 - radius^2), 0)`` per row that
    is not far (0 elsewhere): what the sphere crossing takes the square root of (torch's square
    root, which the caller takes: it is not always the correctly rounded one)."""
    radius_sq = radius**2
    for row in range(out.shape[0]):
        if greedy_distance[row] >= radius:
            out[row] = 0.0
            continue
        length = distance[row]
        half = half_b[row]
        squared = _clamp_min(move_sq[row], 1e-24)
        out[row] = _clamp_min(half * half - squared * (length * length - radius_sq), 0.0)


@njit(
    [
        types.void(
            _f64_3, _f64_1, _f64_1, _f64_1, _f64_1, _f64_1, _f64, _f64, types.Array(dtype, 2, "A")
        )
        for dtype in (types.float32, _f64)
    ],
    **_OPTIONS,
)
def action(parts, greedy_distance, distance, move_sq, half_b, root, radius, diagonal, out):  # fmt: skip
    """The policy's action per row, cast to ``out``'s dtype: the greedy move where the greedy point
    is far, else the landing on the sphere (outside the ball) or the radial exit (inside).

    ``distance``, ``move_sq`` (before its clamp), ``half_b`` and ``root`` (the square root of
    :func:`discriminant`) are read only for the rows that are not far.
    """
    offsets, moves = parts[0], parts[2]
    for row in range(out.shape[0]):
        if greedy_distance[row] >= radius:
            for axis in range(out.shape[1]):
                out[row, axis] = _clamp(moves[row, axis], -1.0, 1.0)
            continue
        length = distance[row]
        squared = _clamp_min(move_sq[row], 1e-24)
        crossing = _clamp((-half_b[row] - root[row]) / squared, 0.0, 1.0)
        outside = length >= radius
        inside_scale = _clamp_min(length, 1e-12)
        for axis in range(out.shape[1]):
            if outside:
                value = crossing * moves[row, axis]
            else:
                offset = offsets[row, axis]
                direction = offset / inside_scale if length > 0 else diagonal
                value = radius * direction - offset
            out[row, axis] = _clamp(value, -1.0, 1.0)


# Relative margins within which a verdict is left to the torch computation: the greedy distance
# (float64, a few ulps from torch's reduction) against the ball's radius, and the distance to
# the target (torch reduces in the action's dtype, within a few of its ulps) against r_a.
BRANCH_SLACK = 1e-9
VERDICT_SLACK = 1e-4


@njit(
    [
        types.void(
            types.Array(obs, 2, "A"),
            types.Array(action, 2, "A"),
            _f64,
            _f64,
            _f64,
            types.boolean,
            types.Array(types.int8, 1, "C"),
        )
        for obs in (types.float32, _f64)
        for action in (types.float32, _f64)
    ],
    **_OPTIONS,
)
def far_verdicts(observation, action, center, ball_radius, radius, euclidean, out):
    """Target-set verdicts of the rows whose greedy point is clearly far from the ball.

    ``out[row]``: ``1`` when the action is within ``radius`` of the target, ``0`` when it is not,
    ``-1`` when this kernel leaves the row to the torch computation: a greedy point near the
    ball (the sphere crossing's branches), a state or an action that is not finite, or a
    distance within :data:`VERDICT_SLACK` of the radius. Elsewhere the target is the greedy
    move (elementwise: the same IEEE operations as :func:`greedy` and :func:`action`, cast to
    the observation's dtype and then to the action's, as the policy and the target set do), the
    difference ``action - target`` is taken in the action's dtype, and the distance (Euclidean,
    or the largest coordinate when not ``euclidean``) in float64: more accurate than torch's in
    the action's dtype, and so far from the radius that both compare alike.
    """
    dim = observation.shape[1]
    # One-element arrays of each dtype: a store rounds to it as Tensor.to does (to nearest).
    as_obs = np.empty(1, dtype=observation.dtype)
    as_action = np.empty(1, dtype=action.dtype)
    for row in range(observation.shape[0]):
        squared = 0.0
        finite = True
        for axis in range(dim):
            value = observation[row, axis]
            if value - value != 0:
                finite = False
            offset = np.float64(value) - center
            greedy_offset = offset - _clamp(offset, -1.0, 1.0)
            squared += greedy_offset * greedy_offset
        greedy_distance = np.sqrt(squared)
        if not finite or greedy_distance < ball_radius * (1.0 + BRANCH_SLACK):
            out[row] = -1
            continue
        total = 0.0
        for axis in range(dim):
            offset = np.float64(observation[row, axis]) - center
            move = (offset - _clamp(offset, -1.0, 1.0)) - offset
            as_obs[0] = _clamp(move, -1.0, 1.0)
            as_action[0] = as_obs[0]
            difference = np.float64(action[row, axis] - as_action[0])
            if difference - difference != 0:
                finite = False
            if euclidean:
                total += difference * difference
            elif abs(difference) > total:
                total = abs(difference)
        distance = np.sqrt(total) if euclidean else total
        if not finite or abs(distance - radius) <= VERDICT_SLACK * radius:
            out[row] = -1
        else:
            out[row] = 1 if distance <= radius else 0
