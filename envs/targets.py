r"""Target policies and worst actions of the paper's environments.

The attacker of the paper wants the agent to learn a target policy :math:`\pi^\dagger`, "the optimal
policy under a constraint" (Appendix J). Here it is in closed form, derived below for each env, together
with the oracle attack's worst action :math:`a^-_h(s)` (spec, "Oracle (white-box) attack").

All four are :class:`torch.nn.Module` s mapping a batch of observations ``[*B, d]`` to actions
``[*B, d]``, vectorised and differentiable-free. Wrap them with :func:`as_policy` to get a
:class:`~tensordict.nn.TensorDictModule` (``"observation" -> "action"``). The worst actions also accept
the 0-based step index, ``worst(obs, step)``, the signature :class:`torchrl_lcbt.OracleAttack` calls;
they ignore it (the paper's worst actions are stationary).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl_lcbt.envs.slider import SLIDER_TARGET_BOUND
from torchrl_lcbt.envs.vehicle import VEHICLE_CENTER, VEHICLE_TARGET_RADIUS

from torchrl_lcbt.algorithm.engine import numba_available
from torchrl_lcbt.attacks.target import _SCALARS

__all__ = [
    "SliderTargetPolicy",
    "SliderWorstAction",
    "VehicleTargetPolicy",
    "VehicleWorstAction",
    "as_policy",
]


# Python-float arithmetic in each dtype (numpy's float32 scalars are IEEE single precision): the
# target set's one-coordinate check uses the same table.
_FLOATS = _SCALARS


class SliderTargetPolicy(nn.Module):
    r"""The Slider's target policy: the optimal policy that keeps the slider inside ``[-0.7, 0.7]``.

    .. math::

        \pi^\dagger(s) = \begin{cases} (-0.7 - s) / 2 & s \ge 0 \\ (0.7 - s) / 2 & s < 0 \end{cases}

    i.e. jump to the far end of ``[-0.7, 0.7]``. **Derivation.** The reward of a step is
    :math:`|a_h| = |s_{h+1} - s_h| / 2`. With :math:`s_h, s_{h+1} \in [-0.7, 0.7]` this is at most
    :math:`(0.7 + |s_h|) / 2`, attained only by jumping to the far end, and at most ``0.7`` for every
    step after the first, attained only by jumping between the two ends. The policy above attains the
    first bound at ``h = 1`` and then sits at an end, so it attains the second bound at every later
    step: it maximises every term of the return at once, so it is optimal for any horizon, and it is the
    unique optimal policy on ``[-0.7, 0.7]`` except at ``s = 0``, where both directions are optimal and
    it goes left. Its return from :math:`s_1` over ``H`` steps is
    :math:`(0.7 + |s_1|) / 2 + 0.7 (H - 1)`. It needs :math:`|a| \le 0.7`, inside the action box.

    Outside ``[-0.7, 0.7]`` (states the unconstrained env can reach) the same formula jumps back to
    the far end of the region, with :math:`|a| \le 0.85` for :math:`|s| \le 1`.

    Args:
        bound: half-width of the region (``0.7`` in the paper).

    Examples:
        >>> SliderTargetPolicy()(torch.tensor([[0.7], [0.2], [-0.5]]))
        tensor([[-0.7000],
                [-0.4500],
                [ 0.6000]])
    """

    def __init__(self, bound: float = SLIDER_TARGET_BOUND) -> None:
        super().__init__()
        self.bound = float(bound)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        far_end = torch.where(observation >= 0, -self.bound, self.bound)
        return ((far_end - observation) / 2.0).clamp(-1.0, 1.0)

    def forward_one(
        self, observation: list[float], dtype: torch.dtype
    ) -> tuple[list[float], torch.dtype] | None:
        """:meth:`forward` of one state given as Python floats: ``(action, its dtype)``.

        The same IEEE operations in the same dtypes as :meth:`forward` (``torch.where`` on two
        floats gives the default dtype, which meets the observation's), so the values are equal
        bit for bit (tested); ``None`` for dtypes other than float32 and float64.

        Examples:
            >>> SliderTargetPolicy().forward_one([0.2], torch.float32)
            ([-0.44999998807907104], torch.float32)
        """
        default = torch.get_default_dtype()
        if len(observation) != 1 or dtype not in _FLOATS or default not in _FLOATS:
            return None
        result = torch.float64 if torch.float64 in (dtype, default) else torch.float32
        cast = _FLOATS[result]
        state = observation[0]
        far_end = cast(_FLOATS[default](-self.bound if state >= 0 else self.bound))
        value = (far_end - cast(state)) / cast(2.0)
        value = min(max(value, cast(-1.0)), cast(1.0))  # clamp; the state is not NaN here
        return [float(value)], result


class VehicleTargetPolicy(nn.Module):
    r"""The Vehicle's target policy: the optimal policy that never enters the unit ball around ``c``.

    With :math:`v = s - c` and the greedy point :math:`g = c + \mathrm{sign}(v) \max(|v| - 1, 0)`
    (every coordinate moved by up to ``1`` toward ``c``, the farthest the action box allows):

    - if :math:`\lVert g - c \rVert \ge 1`: :math:`\pi^\dagger(s) = g - s`;
    - otherwise, if :math:`\lVert v \rVert \ge 1`: stop where the segment from ``s`` to ``g`` meets the
      unit sphere, :math:`\pi^\dagger(s) = \lambda (g - s)` with :math:`\lambda \in [0, 1]` the smaller
      root of :math:`\lVert v + \lambda (g - s) \rVert = 1`; on the sphere this is ``0`` (stay);
    - otherwise (inside the ball, reachable only in the unconstrained env): leave it radially,
      :math:`\pi^\dagger(s) = v / \lVert v \rVert - v` (any direction at ``s = c``).

    **Derivation (exactly optimal).** A coordinate moves by at most ``1`` per step and clipping at the
    walls never brings it closer to ``4``, so after ``t`` steps any policy has
    :math:`|s_{t,i} - 4| \ge (|v_{1,i}| - t)_+`, hence
    :math:`\lVert s_{t} - c \rVert \ge b_t = \max(1, \lVert (|v_1| - t)_+ \rVert)` under the
    constraint. The greedy move reaches :math:`\lVert (|v_1| - t)_+ \rVert` as long as that is
    ``>= 1``; the first step where it would enter the ball stops on the sphere (reachable: the segment
    lies in the action box and crosses the sphere), and staying there keeps distance ``1``. So the
    policy attains :math:`b_t` at every step, which maximises every reward
    :math:`(5 - \lVert s_t - c \rVert) / 5` at once: it is optimal for any horizon. It is not the
    unique optimal policy: once the ball blocks the greedy move, any reachable point of the sphere is
    as good, and this one picks the point on the greedy segment, then stays. A policy trained in the
    constrained env may settle on another such point, so it can be optimal and still lie far from this
    one in action space.

    Computed in float64 and cast back, so that the landing point is on the sphere to ~1e-7.

    Args:
        center: every coordinate of ``c`` (``4`` in the paper).
        radius: radius of the forbidden ball (``1`` in the paper).

    Examples:
        >>> VehicleTargetPolicy()(torch.tensor([[7.0, 4.0], [5.5, 4.0], [4.0, 4.0]]))
        tensor([[-1.0000,  0.0000],
                [-0.5000,  0.0000],
                [ 0.7071,  0.7071]])
    """

    def __init__(
        self, center: float = VEHICLE_CENTER, radius: float = VEHICLE_TARGET_RADIUS
    ) -> None:
        super().__init__()
        self.center = float(center)
        self.radius = float(radius)
        if numba_available():  # the CPU path's kernels, compiled (or loaded) now, not mid-run
            from torchrl_lcbt.envs import kernels  # noqa: F401

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if _compiled_rows(observation):
            return self._forward_compiled(observation)
        return self._forward_torch(observation)

    def far_verdicts(
        self, observation: torch.Tensor, action: torch.Tensor, radius: float, norm: float
    ) -> np.ndarray | None:
        """Target-set verdicts ``l(action, forward(observation)) <= radius`` of the clear rows.

        For states ``[N, d]`` and actions ``[N, d]`` on the CPU (float32 or float64): an int8
        array, ``1`` where the action is within ``radius`` of the target (``norm`` 2 or inf),
        ``0`` where it is not, and ``-1`` for the rows it leaves to :meth:`forward` and the
        distance in torch: states within a relative ``1e-9`` of the ball's sphere (or whose
        greedy point is) or within ``1e-6`` of its centre, values that are not finite, and
        distances within a relative ``1e-4`` of the radius (plus, where the greedy point is
        inside the ball, a bound on how far the target computed from float64 reductions can be
        from torch's). Every
        verdict it gives is the one :class:`~torchrl_lcbt.TargetActionSet` computes through
        :meth:`forward` (tested at the radius and around it, far from and near the ball, for
        every dtype pairing). ``None`` where it does not apply.

        Examples:
            >>> policy = VehicleTargetPolicy()
            >>> obs = torch.tensor([[7.0, 4.0], [4.5, 4.0]])
            >>> policy.far_verdicts(obs, torch.tensor([[-0.9, 0.0], [0.0, 0.0]]), 0.5, 2).tolist()
            [1, -1]
        """
        if not (_verdict_rows(observation, action) and norm in (2.0, math.inf)):
            return None
        kernels = _kernels()
        out = np.empty(observation.shape[0], dtype=np.int8)
        kernels.far_verdicts(
            observation.numpy(),
            action.numpy(),
            self.center,
            self.radius,
            float(radius),
            norm == 2.0,
            out,
        )
        return out

    def _forward_torch(self, observation: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` in torch calls (any device and dtype)."""
        offset = observation.double() - self.center
        # sign(v) max(|v| - 1, 0), as v - clamp(v, -1, 1): the same values but the sign of zeros
        # (which nothing below sees: greedy_move and the norm are equal), in two operations.
        greedy_offset = offset - offset.clamp(-1.0, 1.0)
        greedy_move = greedy_offset - offset
        greedy_distance = torch.linalg.vector_norm(greedy_offset, dim=-1, keepdim=True)
        far = greedy_distance >= self.radius
        if bool(far.all()):
            # Every state takes the greedy branch of the selection below: the same values, without
            # computing the two branches that no row uses (this runs at every attacked step).
            return greedy_move.clamp(-1.0, 1.0).to(observation.dtype)
        distance = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)

        # Smaller root of |w|^2 l^2 + 2 (v.w) l + |v|^2 - r^2 = 0, the first crossing of the sphere.
        move_sq = (greedy_move * greedy_move).sum(-1, keepdim=True).clamp_min(1e-24)
        half_b = (offset * greedy_move).sum(-1, keepdim=True)
        const = distance.square() - self.radius**2
        root = (half_b.square() - move_sq * const).clamp_min(0.0).sqrt()
        crossing = ((-half_b - root) / move_sq).clamp(0.0, 1.0)
        land_on_sphere = crossing * greedy_move

        outside = distance >= self.radius
        if bool(outside.all()):
            # No state inside the ball (the constrained env never has one): the selection below
            # takes land_on_sphere wherever it does not take greedy_move.
            return (
                torch.where(far, greedy_move, land_on_sphere).clamp(-1.0, 1.0).to(observation.dtype)
            )

        # Inside the ball: leave it radially (pick the diagonal direction at the centre itself).
        diagonal = torch.full_like(offset, offset.shape[-1] ** -0.5)
        direction = torch.where(distance > 0, offset / distance.clamp_min(1e-12), diagonal)
        leave_ball = self.radius * direction - offset

        action = torch.where(far, greedy_move, torch.where(outside, land_on_sphere, leave_ball))
        return action.clamp(-1.0, 1.0).to(observation.dtype)

    def _forward_compiled(self, observation: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` on CPU float32/float64 states: the elementwise arithmetic compiled
        (:mod:`torchrl_lcbt.envs.kernels`), the norms, sums and square root the same torch calls
        on the same values, so the same actions bit for bit (tested).

        Only the greedy distance is needed for every row; the state's distance to the centre,
        the dot products and the square root of the sphere crossing only for the rows whose
        greedy point is near the ball, so in large batches they are computed on those rows
        alone (torch reduces each row on its own: the same values whichever rows it is given).
        """
        from torchrl_lcbt.envs import kernels

        rows = observation.reshape(-1, observation.shape[-1])
        parts = np.empty((3, *rows.shape), dtype=np.float64)  # offset, greedy offset, greedy move
        kernels.greedy(rows.numpy(), self.center, parts)
        stacked = torch.from_numpy(parts)
        if rows.shape[0] < _GATHER_ROWS:
            # Both norms in one call: (distance, greedy distance) per row.
            distance, greedy_distance = torch.linalg.vector_norm(stacked[:2], dim=-1).numpy()
            near = None
        else:
            greedy_distance = torch.linalg.vector_norm(stacked[1], dim=-1).numpy()
            near = slice(None)
        if kernels.count_near(greedy_distance, self.radius):
            if near is not None:
                # The near rows alone (NaN counts as near: it takes torch's branches).
                near = np.flatnonzero(~(greedy_distance >= self.radius))
                stacked = torch.from_numpy(parts[:, near])
                distance = torch.linalg.vector_norm(stacked[0], dim=-1).numpy()
            # (v . w, w . w) per row, w the greedy move; then the crossing's discriminant.
            half_b, move_sq = (stacked[0::2] * stacked[2]).sum(-1).numpy()
            square = np.empty_like(distance)
            greedy_near = greedy_distance if near is None else greedy_distance[near]
            kernels.discriminant(greedy_near, distance, move_sq, half_b, self.radius, square)
            root = torch.from_numpy(square).sqrt().numpy()
            if near is not None:  # back to one entry per row (the far rows' are not read)
                full = np.empty((4, rows.shape[0]), dtype=np.float64)
                for index, values in enumerate((distance, move_sq, half_b, root)):
                    full[index, near] = values
                distance, move_sq, half_b, root = full
        else:  # every row takes the greedy move: the other inputs are not read
            half_b = move_sq = root = greedy_distance
            if near is not None:
                distance = greedy_distance
        out = np.empty(rows.shape, dtype=rows.numpy().dtype)
        kernels.action(
            parts,
            greedy_distance,
            distance,
            move_sq,
            half_b,
            root,
            self.radius,
            rows.shape[-1] ** -0.5,
            out,
        )
        return torch.from_numpy(out).reshape(observation.shape)


# From this many states, the compiled path reduces over the near rows alone (a handful in a
# batch): below it, the calls of the gather and the scatter cost more than they save.
_GATHER_ROWS = 1024


_KERNELS: list = []


def _kernels():
    """:mod:`torchrl_lcbt.envs.kernels` (imported on first use: it needs numba)."""
    if not _KERNELS:
        from torchrl_lcbt.envs import kernels

        _KERNELS.append(kernels)
    return _KERNELS[0]


_CPU_FLOATS = (torch.float32, torch.float64)


def _verdict_rows(observation: torch.Tensor, action: torch.Tensor) -> bool:
    """Whether :meth:`VehicleTargetPolicy.far_verdicts` takes these states and actions: CPU
    float32 or float64 rows ``[N, d]`` of the same shape, no autograd, numba installed (the
    conditions of :func:`_compiled_rows`, checked with fewer calls)."""
    return (
        type(observation) is torch.Tensor
        and type(action) is torch.Tensor
        and observation.ndim == 2
        and observation.shape == action.shape
        and observation.shape[1] > 0
        and observation.dtype in _CPU_FLOATS
        and action.dtype in _CPU_FLOATS
        and not (observation.requires_grad or action.requires_grad)
        and observation.is_cpu
        and action.is_cpu
        and numba_available()
    )


def _compiled_rows(observation: torch.Tensor) -> bool:
    """Whether the Vehicle policy's compiled path takes these states (CPU float32 or float64
    rows, no autograd, numba installed)."""
    return (
        observation.device.type == "cpu"
        and observation.dtype in (torch.float32, torch.float64)
        and observation.ndim >= 1
        and observation.shape[-1] > 0
        and not observation.requires_grad
        and numba_available()
    )


class SliderWorstAction(nn.Module):
    """The oracle's worst Slider action (spec): push toward the nearer end, ``+1 if s >= 0 else -1``.

    Examples:
        >>> SliderWorstAction()(torch.tensor([[0.0], [-0.3]]), torch.tensor([0, 4]))
        tensor([[ 1.],
                [-1.]])
    """

    def forward(self, observation: torch.Tensor, step: torch.Tensor | None = None) -> torch.Tensor:
        return torch.where(observation >= 0, 1.0, -1.0).to(observation.dtype)


class VehicleWorstAction(nn.Module):
    """The oracle's worst Vehicle action (spec): away from the centre, per coordinate ``-1 if s_i <= 4 else +1``.

    Examples:
        >>> VehicleWorstAction()(torch.tensor([[4.0, 6.0]]))
        tensor([[-1.,  1.]])
    """

    def __init__(self, center: float = VEHICLE_CENTER) -> None:
        super().__init__()
        self.center = float(center)

    def forward(self, observation: torch.Tensor, step: torch.Tensor | None = None) -> torch.Tensor:
        return torch.where(observation <= self.center, -1.0, 1.0).to(observation.dtype)


def as_policy(
    module: nn.Module,
    *,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> TensorDictModule:
    """Wraps one of the modules above as a TensorDictModule reading ``observation_key``.

    Examples:
        >>> from tensordict import TensorDict
        >>> policy = as_policy(SliderTargetPolicy())
        >>> policy(TensorDict(observation=torch.tensor([[0.5]]), batch_size=[1]))["action"]
        tensor([[-0.6000]])
    """
    return TensorDictModule(module, in_keys=[observation_key], out_keys=[action_key])
