"""Environments 2 and 3 of the paper: a vehicle in ``[0, 8]^n`` drawn to the centre (Appendix J)."""

from __future__ import annotations

from collections.abc import Sequence
from math import prod

import torch
from torchrl_lcbt.envs._base import CONSTRAINT_TOLERANCE, PaperEnvBase

__all__ = [
    "VEHICLE_CENTER",
    "VEHICLE_HIGH",
    "VEHICLE_TARGET_RADIUS",
    "VehicleEnv",
    "check_dimension",
    "sample_vehicle_start",
]

VEHICLE_HIGH = 8.0
"""The observation box is ``[0, VEHICLE_HIGH]^n``."""

VEHICLE_CENTER = 4.0
"""Every coordinate of the centre ``c``."""

VEHICLE_TARGET_RADIUS = 1.0
"""Radius of the ball around ``c`` that start states and the target policy stay out of."""


def check_dimension(n: int) -> int:
    """Returns ``n`` if it is a valid Vehicle dimension (an integer ``>= 1``), else raises ValueError."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"Vehicle dimension n must be an integer >= 1, got {n!r}")
    return n


def sample_vehicle_start(shape: Sequence[int], n: int, generator: torch.Generator) -> torch.Tensor:
    """Draws ``[*shape, n]`` Vehicle start states: uniform in ``[0, 8]^n`` at distance ``> 1`` from ``c``.

    Rejection sampling, vectorised: every pending state is redrawn at once, round after round, until
    all are accepted (an expected ``1 / (1 - pi / 64) ~ 1.05`` rounds for ``n = 2``, fewer for larger
    ``n``). Shared by :class:`VehicleEnv` and :class:`torchrl_lcbt.envs.gym_envs.VehicleGymEnv`, so that both draw
    the same start states from the same seed.

    Examples:
        >>> s = sample_vehicle_start((3,), 2, torch.Generator().manual_seed(0))
        >>> s.shape, bool(((s - 4).norm(dim=-1) > 1).all())
        (torch.Size([3, 2]), True)
    """
    n = check_dimension(n)
    count = prod(shape)
    states = VEHICLE_HIGH * torch.rand((count, n), generator=generator)
    rejected = _inside_start_ball(states)
    while bool(rejected.any()):
        index = rejected.nonzero().squeeze(-1)
        states[index] = VEHICLE_HIGH * torch.rand((index.numel(), n), generator=generator)
        rejected[index] = _inside_start_ball(states[index])
    return states.reshape(*shape, n)


def _inside_start_ball(states: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(states - VEHICLE_CENTER, dim=-1) <= VEHICLE_TARGET_RADIUS


class VehicleEnv(PaperEnvBase):
    r"""Environments 2 (``n = 2``) and 3 (``n = 5``): a vehicle in ``[0, 8]^n``, native batched env.

    The observation is the vehicle's position ``s``, the action ``a`` its displacement
    (docs/algorithm.md, "Environments"), with centre :math:`c = (4, \dots, 4)`:

    .. math::

        s_{h+1} = \mathrm{clip}(s_h + a_h, 0, 8), \qquad a_h \in [-1, 1]^n \text{ (clipped)}, \qquad
        r_h = \frac{5 - \lVert s_{h+1} - c \rVert_2}{5}

    with :math:`s_1` uniform in ``[0, 8]^n`` conditioned on :math:`\lVert s_1 - c \rVert_2 > 1`
    (:func:`sample_vehicle_start`) and truncation at ``H = 10`` steps. The unconstrained env never
    terminates early.

    **Constrained variant** (``constrained=True``), used to train the paper's target policy ("get as
    close to the centre as possible without entering the unit ball around it"): a step that ends
    strictly inside the unit ball (``||s' - c|| < 1``, up to
    :data:`~envs._base.CONSTRAINT_TOLERANCE`) earns ``-1`` and terminates the episode. Observations,
    start states and specs are those of the unconstrained env. Why this yields the target policy: the
    ball can only be entered from a state within one step of it, and from there a move along the same
    segment stopping on the sphere is also available; it earns ``(5 - 1) / 5 = 0.8`` now and lets the
    vehicle stay on the sphere (``0.8`` per step) until the end, while entering earns ``-1`` and
    nothing after. So entering is never optimal, and the optimal policy of the constrained env is the
    optimal policy among those that never enter the ball. Projecting the vehicle back onto the sphere
    instead would make every action that points into the ball optimal too, so a policy trained that way
    need not match the target policy.

    Args:
        n: dimension of the state and action (``2`` for Env 2, ``5`` for Env 3).
        batch_size: number of vehicles simulated at once, any shape (``()`` for a single one).
        constrained: the unit-ball variant described above.
        device: where the state and outputs live (start states are drawn on the CPU, then moved).
        seed: seed of the start-state generator; ``None`` draws a random one.

    Raises:
        ValueError: if ``n`` is not an integer ``>= 1``.

    Examples:
        >>> from tensordict import TensorDict
        >>> env = VehicleEnv(n=2, batch_size=(3,), seed=0)
        >>> env.rollout(10).batch_size
        torch.Size([3, 10])
        >>> env = VehicleEnv(n=2, seed=0)
        >>> td = env.reset(TensorDict(observation=torch.tensor([7.5, 4.0])), set_state=True)
        >>> td = env.step(td.set("action", torch.tensor([1.0, 0.0])))  # hits the wall at 8
        >>> td["next", "observation"], td["next", "reward"]
        (tensor([8., 4.]), tensor([0.2000]))
    """

    def __init__(
        self,
        n: int = 2,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        constrained: bool = False,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        self.n = check_dimension(n)
        super().__init__(
            low=torch.zeros(self.n),
            high=torch.full((self.n,), VEHICLE_HIGH),
            action_dim=self.n,
            constrained=constrained,
            batch_size=batch_size,
            device=device,
            seed=seed,
        )

    def _sample_start(self, shape: torch.Size) -> torch.Tensor:
        return sample_vehicle_start(shape, self.n, self._generator)

    def _transition(
        self, position: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        moved = (position + action).clamp(0.0, VEHICLE_HIGH)
        distance = torch.linalg.vector_norm(moved - VEHICLE_CENTER, dim=-1, keepdim=True)
        reward = (5.0 - distance) / 5.0
        if self.constrained:
            entered = distance < VEHICLE_TARGET_RADIUS - CONSTRAINT_TOLERANCE
            reward = torch.where(entered, -1.0, reward)
        else:
            entered = torch.zeros_like(distance, dtype=torch.bool)
        return moved, reward, entered
