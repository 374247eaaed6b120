"""A small native batched TorchRL env for the attack tests, with episodes that end at different times.

Environment ``i`` of the batch runs episodes of ``lengths[i]`` steps (terminated), so a batch has
episodes ending at different steps and needs partial resets. Dynamics: ``s' = clamp(s + 0.1 a_0, 0, 1)``
in ``[0, 1]``, reward ``1 - |a - 0.5|_1 / d``. The executed action is echoed in the observation
``"executed"`` so tests can see what the base env received.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class DriftEnv(EnvBase):
    def __init__(
        self,
        lengths: list[int] | None = None,
        action_dim: int = 1,
        seed: int = 0,
        action_spec=None,
    ) -> None:
        lengths = lengths if lengths is not None else [10]
        batch_size = torch.Size([len(lengths)]) if len(lengths) > 1 else torch.Size([])
        super().__init__(batch_size=batch_size)
        self.lengths = torch.tensor(lengths).reshape(batch_size)
        self.action_dim = action_dim
        shape = (*batch_size, 1)
        self.observation_spec = Composite(
            observation=Bounded(0.0, 1.0, shape=shape),
            executed=Unbounded(shape=(*batch_size, action_dim)),
            count=Unbounded(shape=shape, dtype=torch.long),
            shape=batch_size,
        )
        self.action_spec = (
            action_spec
            if action_spec is not None
            else Bounded(-1.0, 1.0, shape=(*batch_size, action_dim))
        )
        self.reward_spec = Unbounded(shape=shape)
        self.done_spec = Composite(
            done=Categorical(2, shape=shape, dtype=torch.bool),
            terminated=Categorical(2, shape=shape, dtype=torch.bool),
            truncated=Categorical(2, shape=shape, dtype=torch.bool),
            shape=batch_size,
        )
        self._generator = torch.Generator().manual_seed(seed)
        self.state = torch.zeros(shape)
        self.count = torch.zeros(shape, dtype=torch.long)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else seed)

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        shape = (*self.batch_size, 1)
        reset = torch.ones(shape, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            reset = tensordict.get("_reset").reshape(shape)
        fresh = torch.rand(shape, generator=self._generator)
        self.state = torch.where(reset, fresh, self.state)
        self.count = torch.where(reset, torch.zeros_like(self.count), self.count)
        return TensorDict(
            observation=self.state.clone(),
            executed=torch.zeros(*self.batch_size, self.action_dim),
            count=self.count.clone(),
            done=torch.zeros(shape, dtype=torch.bool),
            terminated=torch.zeros(shape, dtype=torch.bool),
            truncated=torch.zeros(shape, dtype=torch.bool),
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        self.state = (self.state + 0.1 * action[..., :1]).clamp(0.0, 1.0)
        self.count = self.count + 1
        reward = 1.0 - (action - 0.5).abs().mean(-1, keepdim=True)
        terminated = self.count >= self.lengths.unsqueeze(-1)
        return TensorDict(
            observation=self.state.clone(),
            executed=action.clone(),
            count=self.count.clone(),
            reward=reward,
            done=terminated.clone(),
            terminated=terminated,
            truncated=torch.zeros_like(terminated),
            batch_size=self.batch_size,
        )
