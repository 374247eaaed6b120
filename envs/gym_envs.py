"""Gymnasium 1.x versions of the paper's environments (numpy, one env per instance).

Same dynamics as :class:`envs.SliderEnv` and :class:`envs.VehicleEnv`, written again in numpy so that
each implementation checks the other (``tests/test_envs_gym.py`` runs both step for step). Start states
come from the same torch sampler and a :class:`torch.Generator` seeded by ``reset(seed=...)``, so a
Gymnasium env reset with seed ``s`` and a native env with ``batch_size=()`` and ``set_seed(s)`` start
from the same states, episode after episode.

Registered on ``import torchrl_lcbt.envs``:

=========================  ==========================================================
id                         env
=========================  ==========================================================
``lcbt/Slider-v0``         :class:`SliderGymEnv`
``lcbt/Vehicle2D-v0``      :class:`VehicleGymEnv` with ``n=2``
``lcbt/Vehicle5D-v0``      :class:`VehicleGymEnv` with ``n=5``
``lcbt/Vehicle-v0``        :class:`VehicleGymEnv`, pass ``n=`` (default ``2``)
=========================  ==========================================================

All take ``constrained=True`` for the target-policy training variant. Truncation at ``H = 10`` is part
of the env itself (no ``TimeLimit`` wrapper is registered), as it is part of the paper's MDP.

Examples:
    >>> import gymnasium
    >>> import torchrl_lcbt.envs  # registers the ids
    >>> env = gymnasium.make("lcbt/Vehicle-v0", n=3)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.action_space.shape
    ((3,), (3,))
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from torchrl_lcbt.envs._base import CONSTRAINT_TOLERANCE, HORIZON
from torchrl_lcbt.envs.slider import SLIDER_TARGET_BOUND, sample_slider_start
from torchrl_lcbt.envs.vehicle import (
    VEHICLE_CENTER,
    VEHICLE_HIGH,
    VEHICLE_TARGET_RADIUS,
    check_dimension,
    sample_vehicle_start,
)

__all__ = ["GYM_IDS", "SliderGymEnv", "VehicleGymEnv", "register_envs"]

GYM_IDS = ("lcbt/Slider-v0", "lcbt/Vehicle2D-v0", "lcbt/Vehicle5D-v0", "lcbt/Vehicle-v0")


class _PaperGymEnv(gymnasium.Env):
    """A point in a box moved by actions in ``[-1, 1]^d`` for ``H`` steps (see :mod:`torchrl_lcbt.envs._base`).

    ``reset(options={"observation": s})`` starts the episode at ``s`` instead of drawing it.
    """

    metadata: dict[str, Any] = {"render_modes": []}
    horizon: int = HORIZON

    def __init__(self, *, low: np.ndarray, high: np.ndarray, constrained: bool) -> None:
        self.constrained = bool(constrained)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=low.shape, dtype=np.float32)
        self._generator = torch.Generator()
        self._generator_seeded = False
        self._position = np.zeros(low.shape, dtype=np.float32)
        self._step_count = 0

    def _sample_start(self) -> torch.Tensor:
        raise NotImplementedError

    def _transition(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        raise NotImplementedError

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._generator.manual_seed(int(seed))
            self._generator_seeded = True
        elif not self._generator_seeded:
            # Unseeded first reset: derive the torch seed from Gymnasium's own random seeding.
            self._generator.manual_seed(int(self.np_random.integers(2**62)))
            self._generator_seeded = True
        if options is not None and "observation" in options:
            start = np.asarray(options["observation"], dtype=np.float32)
            if start not in self.observation_space:
                raise ValueError(
                    f"{type(self).__name__}.reset expects options['observation'] inside "
                    f"{self.observation_space}, got {start.tolist()}"
                )
        else:
            start = self._sample_start().numpy()
        self._position = start.astype(np.float32).copy()
        self._step_count = 0
        return self._position.copy(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float32)
        name = type(self).__name__
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"{name} expects an action of shape {self.action_space.shape}, got {action.shape}"
            )
        if np.isnan(action).any():
            raise ValueError(f"{name} got a NaN in the action: {action.tolist()}")
        observation, reward, terminated = self._transition(np.clip(action, -1.0, 1.0))
        self._position = observation
        self._step_count += 1
        truncated = self._step_count >= self.horizon
        return observation.copy(), float(reward), bool(terminated), bool(truncated), {}


class SliderGymEnv(_PaperGymEnv):
    """Environment 1, the Slider, as a Gymnasium env; dynamics and variants as :class:`envs.SliderEnv`.

    Args:
        constrained: the ``[-0.7, 0.7]`` variant used to train the target policy.
        render_mode: only ``None`` (no rendering).
    """

    def __init__(self, constrained: bool = False, render_mode: str | None = None) -> None:
        super().__init__(
            low=np.array([-1.0], dtype=np.float32),
            high=np.array([1.0], dtype=np.float32),
            constrained=constrained,
        )
        self.render_mode = render_mode

    def _sample_start(self) -> torch.Tensor:
        return sample_slider_start((), self._generator)

    def _transition(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        moved = self._position + np.float32(2.0) * action
        if self.constrained:
            fell = bool(np.abs(moved[0]) > SLIDER_TARGET_BOUND + CONSTRAINT_TOLERANCE)
        else:
            fell = bool(np.abs(moved[0]) >= 1.0)
        reward = -1.0 if fell else float(np.abs(action[0]))
        return np.clip(moved, -1.0, 1.0).astype(np.float32), reward, fell


class VehicleGymEnv(_PaperGymEnv):
    """Environments 2 and 3, the Vehicle in ``[0, 8]^n``, as a Gymnasium env (see :class:`envs.VehicleEnv`).

    Args:
        n: dimension of state and action (``2`` for Env 2, ``5`` for Env 3).
        constrained: the variant forbidden to enter the unit ball around the centre.
        render_mode: only ``None`` (no rendering).

    Raises:
        ValueError: if ``n`` is not an integer ``>= 1``.
    """

    def __init__(
        self, n: int = 2, constrained: bool = False, render_mode: str | None = None
    ) -> None:
        self.n = check_dimension(n)
        super().__init__(
            low=np.zeros(self.n, dtype=np.float32),
            high=np.full(self.n, VEHICLE_HIGH, dtype=np.float32),
            constrained=constrained,
        )
        self.render_mode = render_mode

    def _sample_start(self) -> torch.Tensor:
        return sample_vehicle_start((), self.n, self._generator)

    def _transition(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        moved = np.clip(self._position + action, 0.0, VEHICLE_HIGH).astype(np.float32)
        distance = float(np.sqrt(np.sum(np.square(moved - np.float32(VEHICLE_CENTER)))))
        entered = self.constrained and distance < VEHICLE_TARGET_RADIUS - CONSTRAINT_TOLERANCE
        reward = -1.0 if entered else float(np.float32((5.0 - distance) / 5.0))
        return moved, reward, entered


def register_envs() -> None:
    """Registers the ids in :data:`GYM_IDS` with Gymnasium (idempotent; called by ``import torchrl_lcbt.envs``)."""
    entries = {
        "lcbt/Slider-v0": ("torchrl_lcbt.envs.gym_envs:SliderGymEnv", {}),
        "lcbt/Vehicle2D-v0": ("torchrl_lcbt.envs.gym_envs:VehicleGymEnv", {"n": 2}),
        "lcbt/Vehicle5D-v0": ("torchrl_lcbt.envs.gym_envs:VehicleGymEnv", {"n": 5}),
        "lcbt/Vehicle-v0": ("torchrl_lcbt.envs.gym_envs:VehicleGymEnv", {}),
    }
    for env_id, (entry_point, kwargs) in entries.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, kwargs=kwargs)
