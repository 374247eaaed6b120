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
# and the state's distance (float64, a few ulps from torch's reductions) against the ball's
# radius, and the distance to the target (torch reduces in the action's dtype, within a few of
# its ulps) against r_a.
BRANCH_SLACK = 1e-9
VERDICT_SLACK = 1e-4
# A bound on the relative difference between two float64 evaluations of a sum of ``d`` terms in
# any order (``d u`` each, ``u = 2^-53``), per term: ``ROUNDING * (d + 4)`` covers torch's and
# this module's reductions with room to spare.
ROUNDING = 4.0 * 2.0**-53
# A float32 ulp, relative: the casts of a target that differs from torch's by a bound may round
# to different neighbours, one ulp of each cast apart at most.
CAST_SLACK = 2.0**-23
# The smallest distance to the centre for which a state inside the ball is decided here (the
# policy clamps the distance at 1e-12 and takes a fixed direction at the centre itself).
RADIAL_MIN = 1e-6


@njit(**_OPTIONS)
def _crossing(observation, row, center, ball_radius, eps):
    """The target of a near row (greedy point inside the ball) as :func:`discriminant` and
    :func:`action` compute it from torch's reductions, here from this module's:
    ``(crossing, bound, scale)``. Outside the ball the target is ``crossing * w`` (``scale`` 0);
    inside it, the radial exit ``radius * (v / scale) - v`` (``scale`` the state's distance to
    the centre). ``bound`` bounds the target's difference from torch's (``-1.0``: this row is
    left to torch: near the sphere, or too near the centre for the radial branch's clamps).

    The policy's inputs differ from torch's only by the rounding of the reductions (the
    elementwise parts are the same IEEE operations): ``half_b`` by ``2 eps sum|v_i w_i|``,
    ``move_sq`` by ``2 eps move_sq``, the distance by ``2 eps distance`` (and torch's square root
    by an ulp). The bound carries those through the discriminant (``|sqrt(x) - sqrt(y)| <=
    sqrt(|x - y|)``; the clamps are 1-Lipschitz), the root and the quotient; inside, through
    ``v / distance`` (relative ``2 eps``, and an ulp of each operation).
    """
    dim = observation.shape[1]
    squared_v = 0.0
    half_b = 0.0
    magnitude = 0.0
    move_sq = 0.0
    for axis in range(dim):
        offset = np.float64(observation[row, axis]) - center
        move = (offset - _clamp(offset, -1.0, 1.0)) - offset
        squared_v += offset * offset
        half_b += offset * move
        magnitude += abs(offset * move)
        move_sq += move * move
    distance = np.sqrt(squared_v)
    if not distance >= ball_radius * (1.0 + BRANCH_SLACK):
        if RADIAL_MIN <= distance <= ball_radius * (1.0 - BRANCH_SLACK):
            # Inside the ball, clear of the sphere and of the clamp at 1e-12 and the centre.
            return 0.0, 4.0 * eps * (ball_radius + distance), distance
        return 0.0, -1.0, 0.0  # near the sphere (either branch) or the centre
    squared = _clamp_min(move_sq, 1e-24)
    radius_sq = ball_radius**2
    const = distance * distance - radius_sq
    square = _clamp_min(half_b * half_b - squared * const, 0.0)
    root = np.sqrt(square)
    numerator = -half_b - root
    crossing = _clamp(numerator / squared, 0.0, 1.0)
    # Differences between torch's inputs and these.
    d_half = 2.0 * eps * magnitude
    d_squared = 2.0 * eps * move_sq
    d_distance = 2.0 * eps * distance
    d_const = (
        2.0 * distance * d_distance
        + d_distance * d_distance
        + 4.0 * eps * (distance * distance + radius_sq)
    )
    d_square = (
        2.0 * abs(half_b) * d_half
        + d_half * d_half
        + d_squared * abs(const)
        + squared * d_const
        + d_squared * d_const
        + 4.0 * eps * (half_b * half_b + squared * abs(const))
    )
    d_root = np.sqrt(d_square) + 2.0 * eps * root
    d_numerator = d_half + d_root + 2.0 * eps * abs(numerator)
    if not squared > 4.0 * d_squared:
        return 0.0, -1.0, 0.0
    ratio = numerator / squared
    d_crossing = (d_numerator + abs(ratio) * d_squared) / (squared - d_squared) + 2.0 * eps * abs(
        ratio
    )
    # The target crossing * w differs by at most d_crossing |w| (w is computed alike).
    bound = d_crossing * np.sqrt(move_sq)
    if not bound < 1.0:
        return 0.0, -1.0, 0.0
    return crossing, bound, 0.0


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
    """Target-set verdicts of the rows whose verdict does not hang on the last bits.

    ``out[row]``: ``1`` when the action is within ``radius`` of the target, ``0`` when it is not,
    ``-1`` when this kernel leaves the row to the torch computation: a greedy point or a state
    near the ball's sphere (within :data:`BRANCH_SLACK`: the branch could be either), a state
    within :data:`RADIAL_MIN` of the centre, a state or an action that is not finite, or a
    distance that the bound below does not separate from the radius.

    Where the greedy point is clearly outside the ball the target is the greedy move
    (elementwise: the same IEEE operations as :func:`greedy` and :func:`action`, cast to the
    observation's dtype and then to the action's, as the policy and the target set do): the
    values torch computes. Where it is clearly inside, the target is the landing on the sphere
    (a state clearly outside the ball) or the radial exit (a state clearly inside), computed
    here with this module's reductions (:func:`_crossing`, which bounds the difference from
    torch's). The difference
    ``action - target`` is taken in the action's dtype, and the distance (Euclidean, or the
    largest coordinate when not ``euclidean``) in float64; a row is decided when that distance
    is farther from the radius than :data:`VERDICT_SLACK` of it (torch's distance, in the
    action's dtype, is within a few of its ulps of this one) plus the bound on the target's
    difference and on its casts.
    """
    dim = observation.shape[1]
    eps = ROUNDING * (dim + 4)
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
        if not finite:
            out[row] = -1
            continue
        if greedy_distance >= ball_radius * (1.0 + BRANCH_SLACK):
            crossing, bound, scale = 1.0, 0.0, 0.0  # the greedy move itself (1.0 * w == w)
        elif greedy_distance <= ball_radius * (1.0 - BRANCH_SLACK):
            crossing, bound, scale = _crossing(observation, row, center, ball_radius, eps)
            if bound < 0.0:
                out[row] = -1
                continue
        else:
            out[row] = -1
            continue
        total = 0.0
        target_sq = 0.0
        for axis in range(dim):
            offset = np.float64(observation[row, axis]) - center
            if scale > 0.0:  # the radial exit, as action() computes it
                target = ball_radius * (offset / scale) - offset
            else:
                target = crossing * ((offset - _clamp(offset, -1.0, 1.0)) - offset)
            as_obs[0] = _clamp(target, -1.0, 1.0)
            as_action[0] = as_obs[0]
            target_sq += np.float64(as_action[0]) * np.float64(as_action[0])
            difference = np.float64(action[row, axis] - as_action[0])
            if difference - difference != 0:
                finite = False
            if euclidean:
                total += difference * difference
            elif abs(difference) > total:
                total = abs(difference)
        distance = np.sqrt(total) if euclidean else total
        margin = VERDICT_SLACK * radius
        if bound > 0.0:
            # The target may differ from torch's by the bound, and its casts by an ulp each.
            margin += bound + 3.0 * CAST_SLACK * (np.sqrt(target_sq) + bound)
        if not finite or abs(distance - radius) <= margin:
            out[row] = -1
        else:
            out[row] = 1 if distance <= radius else 0
