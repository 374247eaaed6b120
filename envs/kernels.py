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
