"""Shared machinery of the paper's native TorchRL environments.

Both environments of Appendix J are "a point in a box moved by a bounded action for ``H`` steps". This
module holds what they share: the specs, the internal state (position and step counter), partial resets,
seeding, truncation at the horizon and the validation of actions. The subclasses only say how one step
moves the point (:meth:`PaperEnvBase._transition`) and how start states are drawn
(:meth:`PaperEnvBase._sample_start`).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["HORIZON", "CONSTRAINT_TOLERANCE", "PaperEnvBase"]

HORIZON = 10
"""Episode length ``H`` of every environment in the paper (Appendix J; docs/algorithm.md, "Environments")."""

CONSTRAINT_TOLERANCE = 1e-5
"""Slack allowed on the constrained region's boundary.

The analytic target policies land exactly on the boundary of their region (``s = +-0.7`` for the Slider,
``||s - c|| = 1`` for the Vehicle); in float32 the landing point may miss it by a few ulps. A tolerance
far below any action scale keeps such a step inside the region.
"""


class PaperEnvBase(EnvBase):
    """A batch of points in an observation box, moved by actions in ``[-1, 1]^d`` for ``H`` steps.

    The state lives inside the environment (two tensors, the position and the number of steps taken
    since the last reset) rather than in the input tensordict. Reading the state back from
    ``"observation"`` would break as soon as a user puts an in-place observation transform (e.g.
    :class:`~torchrl.envs.ObservationNorm`) in front of the env, since TorchRL hands the *transformed*
    observation back to ``_step``. The position is always equal to the last observation written.

    Start states are drawn from a CPU :class:`torch.Generator` and then moved to the env's device, so
    one seed gives the same start states on every device and in the Gymnasium versions of the envs
    (:mod:`torchrl_lcbt.envs.gym_envs`).

    ``reset(td, set_state=True)`` starts the episodes at ``td["observation"]`` instead of drawing them
    (handy to reproduce a hand-computed trajectory).

    Truncation follows Gymnasium's ``TimeLimit``: ``truncated`` is ``True`` at the ``H``-th step of an
    episode whether or not the episode also terminates there; ``done = terminated | truncated``.
    """

    horizon: int = HORIZON
    _supports_set_state = True

    def __init__(
        self,
        *,
        low: torch.Tensor,
        high: torch.Tensor,
        action_dim: int,
        constrained: bool,
        batch_size: Sequence[int] | torch.Size,
        device: torch.device | str | None,
        seed: int | None,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        batch = self.batch_size
        self.constrained = bool(constrained)
        self.action_dim = int(action_dim)
        obs_dim = low.numel()
        self.observation_spec = Composite(
            observation=Bounded(
                low=low.expand(*batch, obs_dim),
                high=high.expand(*batch, obs_dim),
                shape=(*batch, obs_dim),
                dtype=torch.float32,
                device=self.device,
            ),
            shape=batch,
            device=self.device,
        )
        self.action_spec = Bounded(
            low=-1.0,
            high=1.0,
            shape=(*batch, self.action_dim),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {
                key: Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=self.device)
                for key in ("done", "terminated", "truncated")
            },
            shape=batch,
            device=self.device,
        )
        self._store(
            torch.zeros(*batch, obs_dim, device=self.device),
            torch.zeros((*batch, 1), dtype=torch.long, device=self.device),
        )
        self._generator = torch.Generator()
        self.set_seed(seed)

    # -- what a subclass defines -------------------------------------------------------------------

    @abc.abstractmethod
    def _transition(
        self, position: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of the dynamics.

        Args:
            position: ``[*B, obs_dim]`` current positions.
            action: ``[*B, d]`` actions, already clipped to ``[-1, 1]``.

        Returns:
            ``(next_observation [*B, obs_dim], reward [*B, 1], terminated bool [*B, 1])``.
        """

    @abc.abstractmethod
    def _sample_start(self, shape: torch.Size) -> torch.Tensor:
        """Draws ``[*shape, obs_dim]`` start states on the CPU from ``self._generator``."""

    # -- EnvBase -----------------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        batch = self.batch_size
        if kwargs.get("set_state") and tensordict is not None and "observation" in tensordict:
            start = self._checked_start(tensordict.get("observation"))
        else:
            start = self._sample_start(batch).to(self.device)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            self._store(start, torch.zeros_like(self._step_count))
        else:
            mask = mask.reshape(*batch, 1).to(self.device)
            self._store(
                torch.where(mask, start, self._position), torch.where(mask, 0, self._step_count)
            )
        false = torch.zeros((*batch, 1), dtype=torch.bool, device=self.device)
        return self._output(
            {
                "observation": self._position,
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            }
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_action(tensordict.get("action"))
        observation, reward, terminated = self._transition(self._position, action.clamp(-1.0, 1.0))
        step_count = self._step_count + 1
        self._store(observation, step_count)
        truncated = step_count >= self.horizon
        return self._output(
            {
                "observation": observation,
                "reward": reward,
                "done": terminated | truncated,
                "terminated": terminated,
                "truncated": truncated,
            }
        )

    # -- state and outputs -------------------------------------------------------------------------

    def _store(self, position: torch.Tensor, step_count: torch.Tensor) -> None:
        # Plain attributes, written through __dict__: EnvBase's and nn.Module's __setattr__ cost
        # ~15 us each, a tenth of a whole step at small batch sizes. `to` moves them explicitly.
        self.__dict__["_position"] = position
        self.__dict__["_step_count"] = step_count

    def _output(self, entries: dict[str, torch.Tensor]) -> TensorDictBase:
        # Every entry is built here with the env's batch shape and device, so the validation of
        # the public constructor (~40 us, a third of a step at batch size 1) is skipped.
        return TensorDict._new_unsafe(entries, batch_size=self.batch_size, device=self.device)

    def to(self, device: torch.device | str) -> PaperEnvBase:
        env = super().to(device)
        if "_position" in self.__dict__:
            self._store(self._position.to(self.device), self._step_count.to(self.device))
        return env

    # -- input checks ------------------------------------------------------------------------------

    def _checked_action(self, action: torch.Tensor | None) -> torch.Tensor:
        name = type(self).__name__
        expected = (*self.batch_size, self.action_dim)
        if action is None:
            raise KeyError(f"{name}.step expects an 'action' entry in the tensordict, got none")
        if tuple(action.shape) != expected:
            raise ValueError(
                f"{name} expects an action of shape {expected} (batch_size + (action_dim,)), "
                f"got {tuple(action.shape)}"
            )
        action = action.to(device=self.device, dtype=torch.float32)
        if torch.isnan(action).any():
            raise ValueError(f"{name} got a NaN in the action: {action.tolist()}")
        return action

    def _checked_start(self, observation: torch.Tensor) -> torch.Tensor:
        spec = self.observation_spec["observation"]
        name = type(self).__name__
        if tuple(observation.shape) != tuple(spec.shape):
            raise ValueError(
                f"{name}.reset(set_state=True) expects an observation of shape {tuple(spec.shape)}, "
                f"got {tuple(observation.shape)}"
            )
        observation = observation.to(device=self.device, dtype=torch.float32)
        if not spec.is_in(observation):
            raise ValueError(
                f"{name}.reset(set_state=True) expects an observation inside "
                f"[{spec.space.low.min().item()}, {spec.space.high.max().item()}], "
                f"got {observation.tolist()}"
            )
        return observation.clone()
