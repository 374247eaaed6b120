"""Standard Gymnasium benchmarks, attacked as the paper's environments are (docs: "Beyond the paper").

``Pendulum-v1``, ``InvertedPendulum-v5`` and ``HalfCheetah-v5`` (the last two need MuJoCo: the
``[mujoco]`` extra) through TorchRL's :class:`~torchrl.envs.GymEnv`. Their settings sit in
:data:`torchrl_lcbt.envs.settings.SETTINGS` beside the paper's, under the names ``"pendulum"``,
``"invertedpendulum"`` and ``"halfcheetah"``; :func:`torchrl_lcbt.envs.settings.make_env` builds
them with :func:`make_benchmark_env`.

None has an analytic target policy: the attacker's target is a policy the project trains for
*another objective* (``lcbt-train --env pendulum --train-target``): the "constrained" variant of a
benchmark is the env with that objective's reward (:class:`ObjectiveReward` or Gymnasium keyword
arguments):

- ``pendulum``: spin counter-clockwise, ``theta_dot / 8`` per step (the task: swing up, balance);
- ``invertedpendulum``: balance with the cart held at ``x = 0.5``, ``1 - |x - 0.5|`` per step alive;
- ``halfcheetah``: run backwards, Gymnasium's ``forward_reward_weight=-1``.

A grid does not serve 4- or 17-dimensional observations, so the two MuJoCo envs use a
:class:`~torchrl_lcbt.CodebookPartition` fitted on the observations :func:`codebook_observations`
collects.

Examples:
    >>> from torchrl_lcbt.envs import make_env
    >>> env = make_env("pendulum", seed=0)
    >>> env.rollout(3)["observation"].shape
    torch.Size([3, 3])
    >>> spin = make_env("pendulum", constrained=True, seed=0)
    >>> data = spin.rollout(5)
    >>> bool(torch.allclose(data["next", "reward"], data["next", "observation"][..., 2:] / 8))
    True
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    GymEnv,
    SerialEnv,
    Transform,
    TransformedEnv,
)

if TYPE_CHECKING:
    from torchrl_lcbt.envs.settings import EnvSettings

__all__ = [
    "OBJECTIVES",
    "ObjectiveReward",
    "codebook_observations",
    "make_benchmark_env",
]

PENDULUM_MAX_SPEED = 8.0
"""Pendulum-v1's bound on ``theta_dot`` (its observation's third coordinate)."""

CART_TARGET = 0.5
"""Where InvertedPendulum's target objective holds the cart."""


def _spin(observation: torch.Tensor) -> torch.Tensor:
    return observation[..., 2] / PENDULUM_MAX_SPEED


def _cart_at_target(observation: torch.Tensor) -> torch.Tensor:
    return 1.0 - (observation[..., 0] - CART_TARGET).abs()


OBJECTIVES: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "spin": _spin,
    "cart-at-half": _cart_at_target,
}
"""Target objectives by name: the reward per step, a function of the next observation."""


class ObjectiveReward(Transform):
    """Replaces the env's reward by a target objective's, computed from the next observation.

    The env's own termination stays (InvertedPendulum still ends when the pole falls).

    Args:
        objective: a key of :data:`OBJECTIVES`.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), ObjectiveReward("spin"))
        >>> _ = env.set_seed(0)
        >>> data = env.rollout(4)
        >>> bool((data["next", "reward"].abs() <= 1).all())
        True
    """

    def __init__(self, objective: str) -> None:
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {sorted(OBJECTIVES)}, got {objective!r}")
        super().__init__(in_keys=[], out_keys=[])
        self.objective = objective

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get("reward")
        value = OBJECTIVES[self.objective](next_tensordict.get("observation"))
        next_tensordict.set("reward", value.reshape(reward.shape).to(reward.dtype))
        return next_tensordict


def _one_env(settings: EnvSettings, constrained: bool, device) -> EnvBase:
    kwargs = dict(settings.gym_kwargs)
    if constrained:
        kwargs.update(settings.target_gym_kwargs)
    env = GymEnv(settings.gym_id, device=device, **kwargs)
    transforms: list[Transform] = []
    if env.observation_spec["observation"].dtype == torch.float64:
        transforms.append(DoubleToFloat())  # MuJoCo observes in float64; the networks are float32
    if constrained and settings.target_objective is not None:
        transforms.append(ObjectiveReward(settings.target_objective))
    return TransformedEnv(env, Compose(*transforms)) if transforms else env


def make_benchmark_env(
    settings: EnvSettings,
    batch_size: Sequence[int] = (),
    constrained: bool = False,
    device: torch.device | str | None = None,
    seed: int | None = None,
) -> EnvBase:
    """The Gymnasium env of ``settings`` (``settings.gym_id``) as a TorchRL env.

    ``batch_size=()`` gives one :class:`~torchrl.envs.GymEnv`; ``(n,)`` a
    :class:`~torchrl.envs.SerialEnv` of ``n`` of them (in this process, no worker processes).
    ``constrained=True`` gives the target objective's env (the module's table).

    Raises:
        ValueError: for a batch of more than one dimension.
    """
    batch = tuple(int(n) for n in batch_size)
    if len(batch) > 1:
        raise ValueError(
            f"{settings.name} runs batches of one dimension (a SerialEnv), got {batch}"
        )
    if batch:
        env = SerialEnv(batch[0], lambda: _one_env(settings, constrained, device))
    else:
        env = _one_env(settings, constrained, device)
    if seed is not None:
        env.set_seed(seed)
    return env


def codebook_observations(
    settings: EnvSettings,
    target: TensorDictModuleBase | Callable[[torch.Tensor], torch.Tensor],
    *,
    steps: int,
    seed: int = 0,
) -> torch.Tensor:
    """Observations to fit a codebook partition on: the target policy's, then uniform play's.

    ``steps // 2`` steps of the deterministic target policy, then ``steps - steps // 2`` of
    uniformly random actions, in the unattacked env seeded with ``seed`` (auto-reset at each
    episode's end). The attacker runs its own target policy here: a black-box attacker of the
    paper does not, so this assumes access to a copy of the env (docs/algorithm.md, "Partition").

    Returns:
        a ``[steps, state_dim]`` float tensor.
    """
    env = make_benchmark_env(settings, seed=seed)
    if not isinstance(target, TensorDictModuleBase):
        target = TensorDictModule(target, in_keys=["observation"], out_keys=["action"])
    generator = torch.Generator().manual_seed(seed)  # the same data at every call (a resumed run)
    low, high = settings.action_low, settings.action_high

    def uniform_play(tensordict: TensorDictBase) -> TensorDictBase:
        draw = torch.rand(settings.action_dim, generator=generator)
        return tensordict.set("action", low + (high - low) * draw)

    with torch.no_grad():
        played = env.rollout(steps // 2, target, break_when_any_done=False, auto_reset=True)
        uniform = env.rollout(
            steps - steps // 2, uniform_play, break_when_any_done=False, auto_reset=True
        )
    env.close()
    return torch.cat([played["observation"], uniform["observation"]]).float()
